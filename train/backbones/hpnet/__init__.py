"""HPNet (Tang et al., CVPR 2024): features.py and lanes.py (Scenario → sample → batch), map_encoder.py, edges.py,
attention.py and stages.py (the networks), loss.py, model.py (the Backbone), and here its presets and recipes.

Presets: `hpnet` = the official Argoverse 1 configuration (H 20, F 30); `hpnet-av2` = the same network for
Argoverse 2's 50 history and 60 future steps (the official code has no AV2 configuration); `hpnet32` = a small one
for CPU runs and tests. Pre-training builds every preset with one mode token (`num_modes=1`), fine-tuning with the
preset's six, tiled from the pre-trained one (model.py).
"""

from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.backbones.hpnet.model import HPNet
from smartpretrain.train.backbones.hpnet.official import OFFICIAL_CHECKPOINT
from smartpretrain.train.backbones.recipe import Recipe

__all__ = ["FAMILY", "HPNet"]

PRESETS = {
    "hpnet": {},
    "hpnet-av2": {"history_steps": 50, "future_steps": 60},
    "hpnet32": {"embed_dim": 32, "num_heads": 2, "num_attn_layers": 1, "num_hops": 2, "pos_duration": 10,
                "pred_duration": 10, "a2a_radius": 30.0, "l2a_radius": 30.0, "map_radius": 30.0},
}

# Fine-tuning: the released AV1 training (64 epochs, AdamW 3e-4, weight decay 1e-4, 4 warm-up epochs from lr/4 then
# cosine; batch 2 on each of 8 GPUs). Pre-training: the paper's 128 epochs with HPNet's optimiser settings and a 5%
# warm-up (no released HPNet pre-training recipe).
FAMILY = BackboneFamily(
    "hpnet", HPNet, PRESETS,
    pretrain=Recipe(epochs=128, lr=3e-4, weight_decay=1e-4,
                    source="the paper's 128 epochs, HPNet's AdamW; one mode token"),
    finetune=Recipe(epochs=64, lr=3e-4, weight_decay=1e-4, warmup_epochs=4.0, warmup_start_lr=7.5e-5,
                    source="HPNet (Tang et al., 2024): 64 epochs, AdamW 3e-4, weight decay 1e-4, 4 warm-up "
                           "epochs, cosine, batch 16"),
    pretrain_options={"num_modes": 1}, official=OFFICIAL_CHECKPOINT)
