"""A recipe's gradient clipping (Recipe.grad_clip_norm, Forecast-MAE's official norm 5) acts in the step: with SGD
the update is exactly lr × the gradient scaled to the clipping norm; without it, the raw gradient."""

from __future__ import annotations

import pytest
import torch
from smartpretrain.train.runtime.loop import train_step
from smartpretrain.train.runtime.precision import Precision
from torch import nn


class Quadratic:
    """An objective whose gradient is known: loss = 100 · Σ w (gradient 100 everywhere)."""

    def move(self, batch: object, device: torch.device) -> object:
        return batch

    def losses(self, model: nn.Module, batch: object) -> dict[str, torch.Tensor]:
        return {"loss": 100.0 * model.weight.sum()}


@pytest.mark.parametrize("clip", [None, 5.0, 0.5])
def test_the_update_is_the_clipped_gradient(clip: float | None) -> None:
    model = nn.Linear(4, 4, bias=False)
    before = model.weight.detach().clone()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    train_step(Quadratic(), model, None, torch.device("cpu"), Precision("fp32", torch.device("cpu")), optimizer,
               grad_clip_norm=clip)
    step = (before - model.weight.detach()).norm().item()
    raw_norm = 100.0 * 4  # 16 entries of 100
    assert step == pytest.approx(0.1 * (raw_norm if clip is None else clip), rel=1e-5)
