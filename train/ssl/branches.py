"""Which of SmartPretrain's two encoders an export takes: the momentum one (the official default) unless it is still
mostly its random initialisation, as after a short run, then the online one."""

from __future__ import annotations

from smartpretrain.train.runtime.objective_plugin import check_branch

# `branch="auto"` takes the momentum encoder unless more than this share of it is still its random initialisation.
MAX_INIT_WEIGHT = 0.5


def ema_init_weight(steps: int, total_steps: int, base_momentum: float) -> float:
    """Weight the momentum encoder still puts on its initial (random) value after `steps` EMA updates:
    the product of m(k) for k = 1..steps. After a short run with m0 = 0.996 it is close to 1 (0.91 after 50
    steps of a 50-step run): such an encoder is practically random, while the online one has learned."""
    from smartpretrain.train.ssl.momentum import momentum_at

    weight = 1.0
    for k in range(1, steps + 1):
        weight *= momentum_at(k, total_steps, base_momentum)
    return weight


def choose_branch(branch: str, steps: int, total_steps: int, base_momentum: float) -> tuple[str, float]:
    """("momentum" | "online", EMA init weight); "auto" = momentum (the official default) unless the EMA is still
    mostly its initialisation (short runs: the demo, quick experiments)."""
    check_branch(branch)
    weight = ema_init_weight(steps, total_steps, base_momentum)
    if branch == "auto":
        branch = "momentum" if weight <= MAX_INIT_WEIGHT else "online"
    return branch, weight
