"""A model's training recipe as data: epochs, AdamW learning rate and weight decay, and their schedules.

Each backbone family registers its own recipes for pre-training and for fine-tuning (registry.py), so
`sp-train pretrain --model X` and `sp-train finetune --model X` train X as its authors did unless an option says
otherwise: every schedule option of a run defaults to None and is filled from the recipe when the run starts
(the run's config.json then holds the values used).

Schedule, per optimizer step: the learning rate rises linearly from `warmup_start_lr` to `lr` over the warm-up,
then follows a half cosine down to `final_lr` at the last step. The weight decay of the decay group (layer weights;
never norms, biases or embeddings: train/runtime/optim.py) goes linearly from `weight_decay` to `final_weight_decay`
over the run when that is set, and stays `weight_decay` otherwise. (The released SmartPretrain code ramps the decay of
both of its parameter groups, so its "no-decay" group is decayed too; here the no-decay group stays at 0.)
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Recipe:
    epochs: int
    lr: float
    weight_decay: float
    warmup_epochs: float | None = None  # None: 5% of the run's steps
    warmup_start_lr: float = 0.0
    final_lr: float = 0.0
    final_weight_decay: float | None = None  # None: constant weight decay
    grad_clip_norm: float | None = None  # clip the gradients' total L2 norm to this; None: no clipping
    source: str = ""  # where the numbers come from


# What a family that registers no recipe of its own gets.
DEFAULT_PRETRAIN = Recipe(epochs=128, lr=5e-4, weight_decay=1e-4, source="the paper's 128 epochs; AdamW 5e-4")
DEFAULT_FINETUNE = Recipe(epochs=64, lr=5e-4, weight_decay=1e-4, warmup_epochs=0.0,
                          source="HiVT's published recipe (64 epochs, AdamW 5e-4, weight decay 1e-4, cosine)")

RECIPE_KINDS = ("pretrain", "finetune")
