"""One optimizer step of the loop, and the host reads of the steps that log (loop.py's docstring: no host read in a
step)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import torch
from smartpretrain.train.runtime.nonfinite import NonFiniteGuard
from smartpretrain.train.runtime.objective import Objective
from smartpretrain.train.runtime.precision import Precision
from torch import nn


def train_step(objective: Objective, trained: nn.Module, batch: Any, device: torch.device, precision: Precision,
               optimizer: torch.optim.Optimizer, grad_clip_norm: float | None = None,
               guard: NonFiniteGuard | None = None) -> dict[str, torch.Tensor]:
    """One optimizer step on a batch: move, forward and losses under autocast, backward, gradient clipping when the
    recipe asks for it, optimizer step (through the fp16 gradient scaler). With a `guard`, a step whose loss or
    gradients are not finite changes nothing (runtime/nonfinite.py; its codes in `guard.last`). Returns the
    losses as tensors: no host read here."""
    moved = objective.move(batch, device)
    if guard is not None:
        guard.before_forward()
    with precision.autocast():
        losses = objective.losses(trained, moved)
    optimizer.zero_grad(set_to_none=True)
    precision.backward(losses["loss"])
    codes = guard.check(losses["loss"], optimizer) if guard is not None else None
    if grad_clip_norm is not None:
        precision.clip_grad_norm(optimizer, grad_clip_norm)
    if guard is not None and codes is not None:
        guard.optimizer_step(optimizer, codes)
    else:
        precision.step(optimizer)
    return losses


def logged_scalars(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    """The scalar losses as floats: the host reads of a logging step (they wait for the device)."""
    return {name: float(value.detach()) for name, value in losses.items() if value.ndim == 0}


@dataclass
class Timing:
    """Wall time and data-wait time since the last metrics row, for its `step_ms` and `data_wait_ms`."""

    started: float = field(default_factory=time.perf_counter)
    waited: float = 0.0
    steps: int = 0

    def row(self) -> dict[str, float]:
        steps = max(1, self.steps)
        return {"step_ms": round(1000.0 * (time.perf_counter() - self.started) / steps, 3),
                "data_wait_ms": round(1000.0 * self.waited / steps, 3)}
