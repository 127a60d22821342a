"""The momentum (EMA) branch's schedule and update (paper §4: m = 0.996 raised to 1.0 on a cosine schedule).

m(k) = 1 - (1 - m0) · (cos(π k / K) + 1) / 2: m(0) = m0, m(K/2) = (1 + m0) / 2, m(K) = 1 (the target is frozen at
the end). Parameters follow target ← m · target + (1 - m) · online; buffers (BatchNorm running statistics and the
like) are copied, because averaging counters or statistics of a different network has no meaning.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from smartpretrain.train.ssl.defaults import DEFAULT_BASE_MOMENTUM
from torch import nn


def momentum_at(step: int, total_steps: int, base: float = DEFAULT_BASE_MOMENTUM) -> float:
    """m(step) of the cosine schedule from `base` (step 0) to 1.0 (step >= total_steps)."""
    if total_steps <= 0:
        raise ValueError(f"total_steps must be > 0, got {total_steps}")
    if not 0.0 <= base <= 1.0:
        raise ValueError(f"base momentum must lie in [0, 1], got {base}")
    k = min(max(step, 0), total_steps)
    return 1.0 - (1.0 - base) * (math.cos(math.pi * k / total_steps) + 1.0) / 2.0


@torch.no_grad()
def ema_update_(
    target: nn.Module, online: nn.Module, m: float, *, parameter_names: Iterable[str] | None = None
) -> None:
    """In place: target params ← m·target + (1-m)·online; target buffers ← online buffers.

    Parameters are matched by name (the target is a deep copy of the online module); `parameter_names` limits the
    average to those names (e.g. only what the backbone's `encode` uses). A name missing on either side is an
    error, not silently skipped.
    """
    online_params = dict(online.named_parameters())
    target_params = dict(target.named_parameters())
    names = list(parameter_names) if parameter_names is not None else list(online_params)
    for name in names:
        if name not in online_params or name not in target_params:
            raise KeyError(f"parameter {name!r} is not in both the online and the target module")
        t, o = target_params[name], online_params[name]
        t.mul_(m).add_(o.detach(), alpha=1.0 - m)
    target_buffers = dict(target.named_buffers())
    for name, buffer in online.named_buffers():
        if name not in target_buffers:
            raise KeyError(f"buffer {name!r} is not in the target module")
        target_buffers[name].copy_(buffer)
