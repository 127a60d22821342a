"""Backbones behind one protocol (base.py) and a name registry (registry.py)."""

from .base import AgentIndex, Backbone, Prediction
from .registry import build, names, register

__all__ = ["AgentIndex", "Backbone", "Prediction", "build", "names", "register"]
