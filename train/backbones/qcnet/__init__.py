"""QCNet (Zhou et al., CVPR 2023): features.py + polygons.py + crosswalk.py + vocabulary.py (Scenario → sample →
batch), layers.py + relative.py, encoder.py, decoder.py, loss.py, model.py (the Backbone; `parity=official`: the
official network), official.py (official checkpoints), and here its presets and recipes in the registry.

Presets: `qcnet` = the official AV2 model (50 history steps, 60 future, hidden 128, 8 heads of 16, 6 modes, 64
Fourier bands, 1 map / 2 agent / 2 decoder layers, radii 150 / 50 / 50 / 150 / 150 m, time span 10, 30 t2m steps);
`qcnet32` = the same architecture at CPU size (hidden 32, 2 heads, 16 bands, one layer of each kind, 20 history
steps so that AV1 and WOMD scenarios give pre-training window pairs, smaller radii) for tests, the demo and benches.
"""

from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.backbones.qcnet.model import QCNet
from smartpretrain.train.backbones.qcnet.official import OFFICIAL_CHECKPOINT
from smartpretrain.train.backbones.recipe import Recipe

__all__ = ["FAMILY", "QCNet"]

PRESETS = {
    "qcnet": {},
    "qcnet32": {"embed_dim": 32, "num_heads": 2, "head_dim": 16, "num_freq_bands": 16, "num_map_layers": 1,
                "num_agent_layers": 1, "num_dec_layers": 1, "history_steps": 20, "num_t2m_steps": 20,
                "pl2pl_radius": 50.0, "pl2a_radius": 30.0, "a2a_radius": 30.0, "pl2m_radius": 50.0,
                "a2m_radius": 50.0},
}

FAMILY = BackboneFamily(
    "qcnet", QCNet, PRESETS,
    pretrain=Recipe(epochs=32, lr=1.5e-3, weight_decay=0.01, warmup_epochs=15.0, warmup_start_lr=1e-4,
                    final_lr=1e-6, final_weight_decay=0.1,
                    source="the released SmartPretrain QCNet recipe (train_ssl.sh): 32 epochs, lr 1e-4 → 1.5e-3 "
                           "over 15 warm-up epochs, cosine to 1e-6, weight decay 0.01 → 0.1"),
    finetune=Recipe(epochs=64, lr=5e-4, weight_decay=1e-4, warmup_epochs=0.0,
                    source="QCNet's official defaults (predictors/qcnet.py): 64 epochs, AdamW 5e-4, weight decay "
                           "1e-4, cosine to 0 over T_max = 64, no warm-up"),
    official=OFFICIAL_CHECKPOINT,
)
