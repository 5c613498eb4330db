"""Conventions of sitl_mock as checks: it stands in for the world, so it never imports the companion."""
import ast
from pathlib import Path

import sitl_mock

PACKAGE = Path(sitl_mock.__file__).parent


def _modules():
    return sorted(PACKAGE.glob("*.py"))


def test_that_sitl_mock_never_imports_companion_or_training():
    for path in _modules():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            for name in names:
                assert name.split(".")[0] not in ("companion", "training", "lfc", "torch"), (path.name, name)


def test_that_modules_are_small_and_public_functions_have_docstrings():
    for path in _modules():
        text = path.read_text()
        assert len(text.splitlines()) <= 500, path.name
        tree = ast.parse(text)
        assert ast.get_docstring(tree), path.name
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
                assert ast.get_docstring(node), f"{path.name}: {node.name}"
