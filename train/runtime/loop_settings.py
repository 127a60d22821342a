"""The loop's settings (from a run config), the schedule's length, and the seeds the loop derives per step and per
epoch (loop.py's docstring: exact resume)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from smartpretrain.train.data.stream import ShardStream


@dataclass
class LoopSettings:
    epochs: int
    max_steps: int | None
    batch_size: int
    lr: float
    weight_decay: float
    warmup_steps: int | None  # None: `warmup_epochs` of steps, or 5% of the run when that is None too
    warmup_epochs: float | None
    warmup_start_lr: float
    final_lr: float
    final_weight_decay: float | None
    workers: int
    checkpoint_every: int
    log_every: int
    seed: int
    name: str  # progress bar label and the config's "command"
    precision: str = "auto"  # runtime/precision.py: auto, fp32, bf16, fp16
    compile: bool = False  # torch.compile the trained module
    grad_clip_norm: float | None = None  # the recipe's gradient clipping (None: none)
    on_nonfinite: str = "stop"  # a step with a non-finite loss or gradient: stop or skip (runtime/nonfinite.py)

    @classmethod
    def of(cls, config: Any, name: str) -> LoopSettings:
        """The loop's settings from a run config that has fields of the same names (pretrain, finetune)."""
        names = [f.name for f in dataclasses.fields(cls) if f.name != "name" and hasattr(config, f.name)]
        return cls(**{n: getattr(config, n) for n in names}, name=name)


def step_seed(seed: int, rank: int, step: int) -> int:
    """The seed of torch's global generators for optimizer step `step` on `rank` (loop.py's docstring)."""
    return int(np.random.SeedSequence([int(seed), int(rank), int(step)]).generate_state(1, np.uint64)[0] >> 1)


def loader_seed(seed: int, epoch: int) -> int:
    """The DataLoader generator's seed for an epoch (its workers' seeds follow from it)."""
    return int(np.random.SeedSequence([int(seed), int(epoch), 0x10AD]).generate_state(1, np.uint64)[0] >> 1)


def schedule_length(stream: ShardStream, settings: LoopSettings) -> tuple[int, int, int]:
    """(steps per epoch, total steps, warm-up steps) of a run."""
    per_epoch = max(1, math.ceil(len(stream) / settings.batch_size))
    total = per_epoch * settings.epochs
    if settings.max_steps is not None:
        total = min(total, settings.max_steps)
    if settings.warmup_steps is not None:
        warmup = settings.warmup_steps
    elif settings.warmup_epochs is not None:
        warmup = min(total, round(settings.warmup_epochs * per_epoch))
    else:
        warmup = max(1, total // 20)
    return per_epoch, total, warmup
