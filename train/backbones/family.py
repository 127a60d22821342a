"""A backbone family as one object: how to build it, its size presets, its training recipes, the constructor options
pre-training gives it, and (optionally) how its authors' checkpoints become its weights.

Each model sub-package (hivt/, qcnet/, ...) exports one `BackboneFamily` as `FAMILY`; the registry (registry.py)
finds it there, or through the `smartpretrain.backbones` entry point of any installed distribution, so a family
outside this repository needs no edit here:

    [project.entry-points."smartpretrain.backbones"]
    mynet = "mynet_plugin:FAMILY"
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from smartpretrain.train.backbones.recipe import DEFAULT_FINETUNE, DEFAULT_PRETRAIN, RECIPE_KINDS, Recipe

if TYPE_CHECKING:
    from smartpretrain.train.backbones.base import Backbone
    from smartpretrain.train.backbones.official import OfficialCheckpoint


@dataclass(frozen=True)
class BackboneFamily:
    name: str  # e.g. "hivt"; `--model hivt` builds the factory's own defaults
    factory: Callable[..., Backbone]  # the Backbone class (or a function) taking the constructor options
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # "hivt64" -> constructor options
    pretrain: Recipe = DEFAULT_PRETRAIN  # what fills a pre-training run's unset schedule options (recipe.py)
    finetune: Recipe = DEFAULT_FINETUNE
    # Constructor options pre-training applies unless the run gives them (HPNet: num_modes=1); they are not stored
    # in the encoder file, so fine-tuning builds the preset's own values.
    pretrain_options: Mapping[str, Any] = field(default_factory=dict)
    official: OfficialCheckpoint | None = None  # its authors' checkpoints (train/backbones/official.py), if any

    def recipe(self, kind: str) -> Recipe:
        if kind not in RECIPE_KINDS:
            raise ValueError(f"recipe kind must be one of {RECIPE_KINDS}, got {kind!r}")
        return self.pretrain if kind == "pretrain" else self.finetune
