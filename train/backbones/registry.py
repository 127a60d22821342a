"""Backbone names → constructors with their size presets (`--model hivt64`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .base import Backbone

_PRESETS: dict[str, tuple[str, dict[str, Any]]] = {}
_FAMILIES: dict[str, Callable[..., Backbone]] = {}


def register(family: str, factory: Callable[..., Backbone], presets: dict[str, dict[str, Any]]) -> None:
    """Make `family` (e.g. "hivt") and each preset name (e.g. "hivt64") buildable by `build`."""
    _FAMILIES[family] = factory
    for name, kwargs in presets.items():
        _PRESETS[name] = (family, kwargs)


def _load_builtin() -> None:
    from . import hivt  # noqa: F401 - registers itself


def names() -> list[str]:
    _load_builtin()
    return sorted(set(_PRESETS) | set(_FAMILIES))


def build(name: str, **overrides: Any) -> Backbone:
    """A backbone by preset or family name; `overrides` replace preset values (e.g. history_steps=50)."""
    _load_builtin()
    if name in _PRESETS:
        family, kwargs = _PRESETS[name]
        return _FAMILIES[family](**{**kwargs, **overrides})
    if name in _FAMILIES:
        return _FAMILIES[name](**overrides)
    raise KeyError(f"unknown model {name!r}; known: {', '.join(names())}")
