"""The `lfc` command line: a git-style dispatcher whose subcommands import only what they need."""
