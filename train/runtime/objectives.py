"""The registered pre-training objectives: train/'s own objective packages and the `smartpretrain.objectives` entry
points of installed distributions (schema/plugins.py), by name.

A built-in objective is a sub-package of train/ whose `__init__.py` exports `OBJECTIVE` (train/ssl/, train/mae/).
train/ holds other sub-packages too (backbones/, data/, runtime/, ...), and importing those would pull torch into
`sp-train --help`; so the folder walk reads each `__init__.py` first and imports only those that define
`OBJECTIVE` at their top level.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

from smartpretrain.schema.plugins import PluginRegistry
from smartpretrain.train.runtime.objective_plugin import ObjectivePlugin

GROUP = "smartpretrain.objectives"
ATTRIBUTE = "OBJECTIVE"


def defines(init: Path, attribute: str) -> bool:
    """Whether the module source `init` binds `attribute` at its top level (an assignment or an import)."""
    try:
        tree = ast.parse(init.read_text())
    except (OSError, SyntaxError):
        return False
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == attribute for t in node.targets):
            return True
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == attribute:
            return True
        if isinstance(node, ast.ImportFrom) and any((a.asname or a.name) == attribute for a in node.names):
            return True
    return False


class ObjectiveRegistry(PluginRegistry[ObjectivePlugin]):
    """A PluginRegistry whose folder walk imports only the sub-packages that define the attribute (module
    docstring)."""

    def _builtin_modules(self) -> list[str]:
        spec = importlib.util.find_spec(self.builtin_package)
        folders = spec.submodule_search_locations if spec is not None else None
        found = []
        for folder in folders or ():
            for init in sorted(Path(folder).glob("*/__init__.py")):
                if defines(init, self.attribute):
                    found.append(f"{self.builtin_package}.{init.parent.name}")
        return found


OBJECTIVES = ObjectiveRegistry("objective", GROUP, "smartpretrain.train", ATTRIBUTE, ObjectivePlugin)


def get_objective(name: str) -> ObjectivePlugin:
    """The objective called `name`; an unknown one is a PluginError listing the registered ones."""
    return OBJECTIVES.get(name)


def objective_names() -> list[str]:
    return OBJECTIVES.names()
