"""HiVT (Zhou et al., CVPR 2022): features.py (Scenario → sample → batch), layers.py (the networks), model.py (the
Backbone and its loss), and here its presets and recipes in the registry."""

from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.backbones.hivt.model import HiVT
from smartpretrain.train.backbones.hivt.official import OFFICIAL_CHECKPOINT
from smartpretrain.train.backbones.recipe import Recipe

__all__ = ["FAMILY", "HiVT"]

# Fine-tuning: HiVT's published recipe (64 epochs, AdamW 5e-4, weight decay 1e-4, cosine, no warm-up).
# Pre-training: the paper's 128 epochs with HiVT's optimiser settings and a 5% warm-up (no released HiVT recipe).
FAMILY = BackboneFamily(
    "hivt", HiVT, {"hivt64": {"embed_dim": 64}, "hivt128": {"embed_dim": 128}},
    pretrain=Recipe(epochs=128, lr=5e-4, weight_decay=1e-4, source="the paper's 128 epochs, HiVT's AdamW"),
    finetune=Recipe(epochs=64, lr=5e-4, weight_decay=1e-4, warmup_epochs=0.0,
                    source="HiVT (Zhou et al., 2022): 64 epochs, AdamW 5e-4, weight decay 1e-4, cosine"),
    official=OFFICIAL_CHECKPOINT)
