"""Backbones: the contract (base.py), shared building blocks (layers/), one sub-package per model (hivt/), and the
name registry with each family's presets and recipes (registry.py, recipe.py)."""

from smartpretrain.train.backbones.base import AgentIndex, Backbone, Prediction
from smartpretrain.train.backbones.recipe import Recipe
from smartpretrain.train.backbones.registry import build, families, names, recipe, register

__all__ = ["AgentIndex", "Backbone", "Prediction", "Recipe", "build", "families", "names", "recipe", "register"]
