"""Forecast-MAE (Cheng et al., ICCV 2023): features.py + lanes.py (Scenario → sample → batch in the focal frame),
the networks (agent_embedding.py, neighborhood_attention.py, lane_embedding.py, decoder.py), model.py (the Backbone,
its loss and its tokens for the MAE objective), and here its presets and recipes in the registry."""

from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.backbones.forecast_mae.model import ForecastMAE
from smartpretrain.train.backbones.forecast_mae.official import OFFICIAL_CHECKPOINT
from smartpretrain.train.backbones.recipe import Recipe

__all__ = ["FAMILY", "ForecastMAE"]

# The official fine-tuning and MAE pre-training configs (conf/config.yaml, trainer_forecast.py, trainer_mae.py): 60
# epochs, AdamW lr 1e-3, weight decay 1e-4, 10 warm-up epochs (their first epoch at lr/10), cosine to 1e-6, and the
# gradients clipped to total norm 5 (config.yaml's gradient_clip_val / _algorithm norm, which train.py gives the
# Lightning trainer of both phases). The recipe of both parity modes: clipping is training, not the model.
_OFFICIAL = dict(epochs=60, lr=1e-3, weight_decay=1e-4, warmup_epochs=10.0, warmup_start_lr=1e-4, final_lr=1e-6,
                 grad_clip_norm=5.0)
FAMILY = BackboneFamily("forecast_mae", ForecastMAE, {
    "forecast_mae": {},
    # A small CPU preset for tests and quick runs: width 32, 100 m around the focal agent, 2-layer encoder.
    "forecast_mae32": {"embed_dim": 32, "num_heads": 4, "encoder_depth": 2, "radius": 100.0,
                       "lane_hidden": (32, 64)},
}, pretrain=Recipe(**_OFFICIAL, source="Forecast-MAE's MAE pre-training: 60 epochs, AdamW 1e-3, weight decay 1e-4, "
                   "10 warm-up epochs, cosine to 1e-6, gradient norm clipped to 5"),
   finetune=Recipe(**_OFFICIAL, source="Forecast-MAE's fine-tuning: 60 epochs, AdamW 1e-3, weight decay 1e-4, "
                   "10 warm-up epochs, cosine to 1e-6, gradient norm clipped to 5"),
   official=OFFICIAL_CHECKPOINT)
