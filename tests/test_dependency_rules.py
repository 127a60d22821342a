"""The layers' dependency rules, read from every import of the package's source (tests may import anything):
schema imports neither convert nor train; train never imports convert; convert never imports train. And every
source folder is a package that setup.py's derived list installs."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("schema", "convert", "train")  # folder = smartpretrain.<folder>
FORBIDDEN = {"schema": {"convert", "train"}, "train": {"convert"}, "convert": {"train"}}


def module_name(path: Path) -> str:
    """The dotted name of a source file of the package (`train/data/stream.py` → smartpretrain.train.data.stream)."""
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(("smartpretrain", *parts[: -1 if parts[-1] == "__init__" else None]))


def imports(source: str, module: str, is_package: bool = False) -> Iterator[tuple[int, str]]:
    """(line, absolute module) of every import in `source`, relative ones resolved; `importlib.import_module` of a
    literal name counts too."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            yield from ((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield node.lineno, target
            yield from ((node.lineno, f"{target}.{alias.name}") for alias in node.names)  # `from x import module`
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            yield node.lineno, node.args[0].value


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "smartpretrain" and parts[1] in LAYERS else None


def violations(path: Path, source: str | None = None) -> list[str]:
    own = path.relative_to(REPO).parts[0]
    text = path.read_text() if source is None else source
    return [f"{path.relative_to(REPO)}:{line}: {own} imports {target}"
            for line, target in imports(text, module_name(path), path.name == "__init__.py")
            if layer_of(target) in FORBIDDEN[own]]


def sources() -> list[Path]:
    return sorted(p for layer in LAYERS for p in (REPO / layer).rglob("*.py"))


def test_the_layers_import_only_what_the_rules_allow() -> None:
    assert len(sources()) > 60  # the package's own files were found
    found = [v for path in sources() for v in violations(path)]
    assert not found, "dependency rules broken:\n" + "\n".join(found)


@pytest.mark.parametrize("where,source", [
    ("schema/shardset.py", "from ..train.data import stream\n"),
    ("schema/storage/http.py", "from ...convert import writer\n"),
    ("train/data/views.py", "import smartpretrain.convert.config as c\n"),
    ("train/backbones/hivt/model.py", "from .... import convert\n"),
    ("convert/writer.py", "importlib.import_module('smartpretrain.train.cli')\n"),
])
def test_the_check_sees_a_forbidden_import_however_it_is_written(where: str, source: str) -> None:
    assert violations(REPO / where, source), source


def test_every_source_folder_is_a_package_the_build_finds() -> None:
    """setup.py derives the package list from the folders holding an `__init__.py`: a folder of sources without
    one would be left out of a (non-editable) install, and every derived package must import by its name."""
    import importlib.util
    import runpy

    derived = runpy.run_path(str(REPO / "setup.py"), run_name="not_main")["layer_packages"]()
    folders = {p.parent for layer in LAYERS for p in (REPO / layer).rglob("*.py")}
    missing = sorted(str(f.relative_to(REPO)) for f in folders if not (f / "__init__.py").exists())
    assert not missing, f"source folders without __init__.py (left out of the wheel): {missing}"
    assert {module_name(init) for layer in LAYERS for init in (REPO / layer).rglob("__init__.py")} == set(derived)
    assert all(importlib.util.find_spec(name) for name in derived)
