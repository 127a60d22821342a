"""Backbone names → constructors with their size presets (`--model hivt64`) and their training recipes."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from smartpretrain.train.backbones.base import Backbone
from smartpretrain.train.backbones.recipe import DEFAULT_FINETUNE, DEFAULT_PRETRAIN, RECIPE_KINDS, Recipe

_PRESETS: dict[str, tuple[str, dict[str, Any]]] = {}
_FAMILIES: dict[str, Callable[..., Backbone]] = {}
_RECIPES: dict[str, dict[str, Recipe]] = {}
_PRETRAIN_OPTIONS: dict[str, dict[str, Any]] = {}


def register(family: str, factory: Callable[..., Backbone], presets: dict[str, dict[str, Any]], *,
             pretrain: Recipe = DEFAULT_PRETRAIN, finetune: Recipe = DEFAULT_FINETUNE,
             pretrain_options: dict[str, Any] | None = None) -> None:
    """Make `family` (e.g. "hivt") and each preset name (e.g. "hivt64") buildable by `build`, with the family's
    pre-training and fine-tuning recipes (recipe.py). `pretrain_options`: constructor options that pre-training
    applies unless the run gives them (HPNet: num_modes=1); they are not stored in the encoder file, so
    fine-tuning builds the preset's own values."""
    _FAMILIES[family] = factory
    _RECIPES[family] = {"pretrain": pretrain, "finetune": finetune}
    _PRETRAIN_OPTIONS[family] = dict(pretrain_options or {})
    for name, kwargs in presets.items():
        _PRESETS[name] = (family, kwargs)


# Sub-packages of backbones/ that are not models.
_NOT_MODELS = frozenset({"layers"})
_loaded = False


def _load_builtin() -> None:
    """Import every model sub-package of backbones/ (each registers itself), so a new model needs no edit here."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    import importlib
    import pkgutil

    from smartpretrain.train.backbones import __path__ as package_path

    for module in pkgutil.iter_modules(package_path):
        if module.ispkg and module.name not in _NOT_MODELS:
            importlib.import_module(f"{__package__}.{module.name}")


def families() -> list[str]:
    """Registered model families (one entry per architecture, e.g. "hivt")."""
    _load_builtin()
    return sorted(_FAMILIES)


def names() -> list[str]:
    _load_builtin()
    return sorted(set(_PRESETS) | set(_FAMILIES))


def presets() -> list[str]:
    """Registered preset names (a preset may share its family's name, as `forecast_mae`)."""
    _load_builtin()
    return sorted(_PRESETS)


def is_preset(name: str) -> bool:
    """Whether `name` is a preset (a family may also name one of its presets, as "hpnet" does)."""
    _load_builtin()
    return name in _PRESETS


def family_of(name: str) -> str:
    """The family of a preset or family name."""
    _load_builtin()
    if name in _PRESETS:
        return _PRESETS[name][0]
    if name in _FAMILIES:
        return name
    raise KeyError(f"unknown model {name!r}; known: {', '.join(names())}")


def recipe(name: str, kind: str) -> Recipe:
    """The `kind` ("pretrain" or "finetune") recipe of a preset's or family's model."""
    if kind not in RECIPE_KINDS:
        raise ValueError(f"recipe kind must be one of {RECIPE_KINDS}, got {kind!r}")
    return _RECIPES[family_of(name)][kind]


def pretrain_options(name: str) -> dict[str, Any]:
    """The options a preset's or family's model is pre-trained with unless a run gives its own."""
    return dict(_PRETRAIN_OPTIONS.get(family_of(name), {}))


def build(name: str, **overrides: Any) -> Backbone:
    """A backbone by preset or family name; `overrides` replace preset values (e.g. history_steps=50)."""
    family = family_of(name)
    kwargs = _PRESETS[name][1] if name in _PRESETS else {}
    return _FAMILIES[family](**{**kwargs, **overrides})
