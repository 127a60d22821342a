"""Plug-ins of one shape: a dataset, a backbone family and an objective are each one object, found the same way.

Every kind has a registry. It finds its plug-ins in two places, so a team adds its own without editing this
project: the built-in sub-packages of one folder (a sub-package that exports the kind's attribute, e.g.
`convert/argoverse2/__init__.py: DATASET = ...`), and the Python entry-point group of the kind (e.g.
`smartpretrain.datasets`), which any installed distribution may add to in its own `pyproject.toml`:

    [project.entry-points."smartpretrain.datasets"]
    mylogs = "mylogs_plugin:DATASET"

The built-ins are declared in this project's entry points too, so `importlib.metadata.entry_points(group=...)`
lists everything a user can name. A plug-in is identified by its name; two different objects under one name are
refused with both origins named (a package shadowing a built-in silently would change what a command does).
Loading is lazy: names come from the entry points and folders without importing heavy parsers, and a plug-in
module should import its own heavy dependencies inside the functions that use them.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points
from typing import Generic, TypeVar

P = TypeVar("P")


class PluginError(LookupError):
    """A plug-in that cannot be found or loaded; the message names it, its origin and what is known."""


@dataclass
class PluginRegistry(Generic[P]):
    """The plug-ins of one kind (module docstring). `name_of` reads a plug-in's own name from its object."""

    kind: str  # "dataset", "backbone family", "objective": for messages
    group: str  # the entry-point group
    builtin_package: str  # dotted package whose sub-packages are the built-ins
    attribute: str  # what a built-in sub-package exports (e.g. "DATASET")
    plugin_type: type  # what every plug-in must be an instance of
    name_of: Callable[[P], str] = field(default=lambda plugin: plugin.name)  # type: ignore[attr-defined]
    _loaded: dict[str, P] = field(default_factory=dict, init=False, repr=False)
    _origins: dict[str, str] = field(default_factory=dict, init=False, repr=False)
    _scanned: bool = field(default=False, init=False, repr=False)

    def register(self, plugin: P, origin: str = "registered in code") -> P:
        """Add `plugin` (what the folder walk and the entry points do; tests and notebooks may call it too)."""
        if not isinstance(plugin, self.plugin_type):
            raise PluginError(f"{self.kind} plug-in from {origin} is a {type(plugin).__name__}, "
                              f"not a {self.plugin_type.__name__}")
        name = self.name_of(plugin)
        known = self._loaded.get(name)
        if known is not None and known is not plugin:
            raise PluginError(f"two {self.kind} plug-ins are named {name!r}: {self._origins[name]} and {origin}; "
                              f"uninstall one or rename it")
        self._loaded[name] = plugin
        self._origins.setdefault(name, origin)
        return plugin

    def get(self, name: str) -> P:
        """The plug-in called `name`, loading what it takes; an unknown name lists the known ones."""
        self._scan()
        if name not in self._loaded:
            raise PluginError(f"unknown {self.kind} {name!r}; known: {', '.join(self.names()) or 'none'}")
        return self._loaded[name]

    def names(self) -> list[str]:
        self._scan()
        return sorted(self._loaded)

    def plugins(self) -> list[P]:
        return [self._loaded[name] for name in self.names()]

    def origin(self, name: str) -> str:
        """Where `name` came from ("built-in smartpretrain.convert.waymo", "entry point ... of dist-1.0")."""
        self.get(name)
        return self._origins[name]

    def __contains__(self, name: object) -> bool:
        self._scan()
        return name in self._loaded

    def __iter__(self) -> Iterator[P]:
        return iter(self.plugins())

    def _scan(self) -> None:
        """Find every plug-in once; a scan that failed (a broken package) fails again on the next call instead of
        leaving a partial list that looks whole."""
        if self._scanned:
            return
        for module_name in self._builtin_modules():
            module = importlib.import_module(module_name)
            plugin = getattr(module, self.attribute, None)
            if plugin is not None:
                self.register(plugin, f"built-in {module_name}")
        for entry in entry_points(group=self.group):
            self.register(self._load_entry(entry), _entry_origin(entry))
        self._scanned = True

    def _builtin_modules(self) -> list[str]:
        package = importlib.import_module(self.builtin_package)
        return [f"{self.builtin_package}.{info.name}" for info in pkgutil.iter_modules(package.__path__)
                if info.ispkg]

    def _load_entry(self, entry: EntryPoint) -> P:
        try:
            return entry.load()
        except Exception as exc:  # a broken third-party package: say which, do not hide the cause
            raise PluginError(f"{self.kind} plug-in {_entry_origin(entry)} failed to load: "
                              f"{type(exc).__name__}: {exc}") from exc


def _entry_origin(entry: EntryPoint) -> str:
    dist = getattr(entry, "dist", None)
    owner = f" of {dist.name} {dist.version}" if dist is not None else ""
    return f"entry point {entry.group}:{entry.name} = {entry.value}{owner}"
