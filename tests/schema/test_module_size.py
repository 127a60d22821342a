"""The style rule for schema/ (the public reader other teams read): no module over 500 lines, no function over 80."""

from __future__ import annotations

import ast
from pathlib import Path

SCHEMA = Path(__file__).resolve().parents[2] / "schema"
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80


def test_no_schema_module_or_function_is_too_long():
    too_long = []
    for path in sorted(SCHEMA.rglob("*.py")):
        source = path.read_text()
        lines = len(source.splitlines())
        if lines > MAX_MODULE_LINES:
            too_long.append(f"{path.relative_to(SCHEMA)}: {lines} lines")
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    too_long.append(f"{path.relative_to(SCHEMA)}:{node.lineno}: {node.name} is {length} lines")
    assert not too_long, too_long
