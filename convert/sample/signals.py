"""Traffic lights of the junction: a two-phase fixed-time controller."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from smartpretrain.convert.sample.road_network import Arm

GREEN, YELLOW, RED = 0, 1, 2


def light_states(rng: np.random.Generator, t: np.ndarray, arms: list[Arm]) -> np.ndarray:
    """Signal state [T, arms] of a two-phase fixed-time controller with a random start offset."""
    g0, g1 = float(rng.uniform(12.0, 30.0)), float(rng.uniform(10.0, 25.0))
    yellow, all_red = 3.0, 1.5
    cycle = g0 + g1 + 2 * (yellow + all_red)
    tc = (t + float(rng.uniform(0.0, cycle))) % cycle
    start1 = g0 + yellow + all_red
    st = np.full((len(t), 2), RED, dtype=np.int8)
    st[tc < g0, 0] = GREEN
    st[(tc >= g0) & (tc < g0 + yellow), 0] = YELLOW
    st[(tc >= start1) & (tc < start1 + g1), 1] = GREEN
    st[(tc >= start1 + g1) & (tc < start1 + g1 + yellow), 1] = YELLOW
    return st[:, [a.phase for a in arms]]
