"""Backbones: the contract (base.py), shared building blocks (layers/), one sub-package per model family (hivt/,
qcnet/, forecast_mae/, hpnet/), each exporting its `BackboneFamily` (family.py), and the registry that finds them
with their presets and recipes (registry.py, recipe.py)."""

from smartpretrain.train.backbones.base import AgentIndex, Backbone, Prediction
from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.backbones.recipe import Recipe
from smartpretrain.train.backbones.registry import build, families, names, recipe, register

__all__ = ["AgentIndex", "Backbone", "BackboneFamily", "Prediction", "Recipe", "build", "families", "names", "recipe",
           "register"]
