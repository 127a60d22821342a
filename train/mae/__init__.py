"""Forecast-MAE's masked-autoencoder pre-training as an objective of the shared loop: masking.py (which tokens are
hidden), model.py (the light decoder and the losses around a MaskedTokenBackbone), objective.py (the loop plug-in),
plugin.py (the registered objective `mae`)."""

from smartpretrain.train.mae.plugin import OBJECTIVE

__all__ = ["OBJECTIVE"]
