"""Backbone names → constructors with their size presets (`--model hivt64`) and their training recipes.

The families are plug-ins (family.py): the model sub-packages of backbones/ and the `smartpretrain.backbones`
entry points (schema/plugins.py). A name is a family's (its factory's defaults) or one of its presets'; preset
names are unique across families.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from smartpretrain.schema.plugins import PluginError, PluginRegistry
from smartpretrain.train.backbones.base import Backbone
from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.backbones.recipe import DEFAULT_FINETUNE, DEFAULT_PRETRAIN, Recipe

FAMILIES: PluginRegistry[BackboneFamily] = PluginRegistry(
    "backbone family", "smartpretrain.backbones", "smartpretrain.train.backbones", "FAMILY", BackboneFamily)


def register(family: str, factory: Callable[..., Backbone], presets: dict[str, dict[str, Any]], *,
             pretrain: Recipe = DEFAULT_PRETRAIN, finetune: Recipe = DEFAULT_FINETUNE,
             pretrain_options: dict[str, Any] | None = None) -> BackboneFamily:
    """Register a family from code (tests, notebooks): the same as a sub-package exporting `FAMILY`. Registering an
    equal family again is a no-op (a test module imported twice); a different one under a known name is refused."""
    made = BackboneFamily(family, factory, presets, pretrain=pretrain, finetune=finetune,
                          pretrain_options=dict(pretrain_options or {}))
    if family in FAMILIES and FAMILIES.get(family) == made:
        return FAMILIES.get(family)
    return FAMILIES.register(made)


def _presets() -> dict[str, BackboneFamily]:
    """Preset name → its family; a preset name two families declare is refused, naming both."""
    owners: dict[str, BackboneFamily] = {}
    for family in FAMILIES:
        for name in family.presets:
            other = owners.setdefault(name, family)
            if other is not family:
                raise PluginError(f"preset {name!r} is declared by two backbone families: {other.name} "
                                  f"({FAMILIES.origin(other.name)}) and {family.name} "
                                  f"({FAMILIES.origin(family.name)})")
    return owners


def families() -> list[str]:
    """Registered model families (one entry per architecture, e.g. "hivt")."""
    return FAMILIES.names()


def names() -> list[str]:
    return sorted(set(_presets()) | set(FAMILIES.names()))


def presets() -> list[str]:
    """Registered preset names (a preset may share its family's name, as `forecast_mae`)."""
    return sorted(_presets())


def is_preset(name: str) -> bool:
    """Whether `name` is a preset (a family may also name one of its presets, as "hpnet" does)."""
    return name in _presets()


def family(name: str) -> BackboneFamily:
    """The family of a preset or family name."""
    owners = _presets()
    if name in owners:
        return owners[name]
    if name in FAMILIES:
        return FAMILIES.get(name)
    raise KeyError(f"unknown model {name!r}; known: {', '.join(names())}")


def family_of(name: str) -> str:
    """The family name of a preset or family name."""
    return family(name).name


def recipe(name: str, kind: str) -> Recipe:
    """The `kind` ("pretrain" or "finetune") recipe of a preset's or family's model."""
    return family(name).recipe(kind)


def pretrain_options(name: str) -> dict[str, Any]:
    """The options a preset's or family's model is pre-trained with unless a run gives its own."""
    return dict(family(name).pretrain_options)


def build(name: str, **overrides: Any) -> Backbone:
    """A backbone by preset or family name; `overrides` replace preset values (e.g. history_steps=50)."""
    chosen = family(name)
    return chosen.factory(**{**chosen.presets.get(name, {}), **overrides})
