"""The style rule for the package's source (schema/, convert/, train/; bench/ and tests/ excepted): no module over
500 lines, no function over 80, so every concept stays small enough to read in one sitting."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("schema", "convert", "train")
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80


def too_long(path: Path, source: str) -> list[str]:
    """Every rule `source` (the text of `path`) breaks, named by file and line."""
    name = path.relative_to(REPO)
    found = []
    lines = len(source.splitlines())
    if lines > MAX_MODULE_LINES:
        found.append(f"{name}: {lines} lines")
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES:
                found.append(f"{name}:{node.lineno}: {node.name} is {length} lines")
    return found


@pytest.mark.parametrize("layer", LAYERS)
def test_no_module_or_function_is_too_long(layer: str) -> None:
    found = [problem for path in sorted((REPO / layer).rglob("*.py")) for problem in too_long(path, path.read_text())]
    assert not found, found


def test_the_rule_sees_a_long_function_and_a_long_module() -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    long_function = f"def f():\n{body}\n"
    path = REPO / "train" / "example.py"
    assert too_long(path, long_function) == ["train/example.py:1: f is 81 lines"]
    assert too_long(path, "x = 1\n" * (MAX_MODULE_LINES + 1)) == ["train/example.py: 501 lines"]
    assert too_long(path, "x = 1\n" * MAX_MODULE_LINES) == []
