"""`python -m sitl_mock ...` = `lfc sitl ...`."""
import sys

from .cli import main

sys.exit(main())
