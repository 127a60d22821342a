"""The pre-training dataset: a ShardStream turned into window pairs, reproducibly and with skips counted.

Each scenario's pair of windows is drawn from a generator seeded by (seed, epoch, dataset, split, scenario id), not
by a per-worker stream of draws: the same scenario in the same epoch gives the same pair for any number of ranks or
DataLoader workers, and after a resume. Scenarios that cannot give a pair (shorter than two windows, or no agent
valid over both) are skipped and counted by reason, as the issue asks.
"""

from __future__ import annotations

import zlib
from collections import Counter
from collections.abc import Iterator

import numpy as np
from torch.utils.data import IterableDataset

from ..schema import Scenario
from .stream import ShardStream
from .views import WindowPair, draw_window_starts, pair_at


def pair_rng(seed: int, epoch: int, scenario: Scenario) -> np.random.Generator:
    """A generator that depends only on the run's seed, the epoch and the scenario's identity."""
    identity = zlib.crc32(f"{scenario.dataset}/{scenario.split}/{scenario.scenario_id}".encode())
    return np.random.default_rng(np.random.SeedSequence([seed, epoch, identity]))


class WindowPairs(IterableDataset):
    """Yields WindowPair objects for a backbone with `history` steps; `skipped` counts what could not pair."""

    def __init__(self, stream: ShardStream, history: int, *, seed: int = 0, ordered: bool = True) -> None:
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        self.stream, self.history, self.seed, self.ordered = stream, history, seed, ordered
        self.skipped: Counter = Counter()  # per process: each DataLoader worker counts its own

    def set_epoch(self, epoch: int) -> None:
        self.stream.set_epoch(epoch)

    def __iter__(self) -> Iterator[WindowPair]:
        for scenario in self.stream:
            starts = draw_window_starts(scenario.num_native_steps, self.history,
                                        pair_rng(self.seed, self.stream.epoch, scenario), ordered=self.ordered)
            if starts is None:
                self.skipped["too short for two windows"] += 1
                continue
            pair = pair_at(scenario, starts[0], starts[1], self.history)
            if pair is None:
                self.skipped["no agent valid over both windows"] += 1
                continue
            yield pair
