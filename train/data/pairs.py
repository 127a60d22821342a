"""The pre-training dataset: a ShardStream turned into window pairs, reproducibly and with skips counted.

Each scenario's pair of windows is drawn from a generator seeded by (seed, epoch, dataset, split, scenario id), not
by a per-worker stream of draws: the same scenario in the same epoch gives the same pair for any number of ranks or
DataLoader workers, and after a resume. Scenarios that cannot give a pair (shorter than two windows, or no agent
valid over both) are skipped and counted by reason.
"""

from __future__ import annotations

import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from smartpretrain.schema import Scenario
from smartpretrain.train.data.stream import ShardStream, SkippedSample
from smartpretrain.train.data.views import WindowPair, draw_window_starts, pair_at
from torch.utils.data import IterableDataset


@dataclass(frozen=True)
class SkippedScenario:
    """Stands in the stream for a scenario that gave no pair (see `WindowPairs(yield_skips=True)`)."""

    scenario_id: str
    reason: str


def pair_rng(seed: int, epoch: int, scenario: Scenario) -> np.random.Generator:
    """A generator that depends only on the run's seed, the epoch and the scenario's identity."""
    identity = zlib.crc32(f"{scenario.dataset}/{scenario.split}/{scenario.scenario_id}".encode())
    return np.random.default_rng(np.random.SeedSequence([seed, epoch, identity]))


class WindowPairs(IterableDataset):
    """Yields WindowPair objects for a backbone with `history` steps; `skipped` counts what could not pair."""

    def __init__(self, stream: ShardStream, history: int, *, seed: int = 0, ordered: bool = True,
                 sampling: str = "uniform", yield_skips: bool = False) -> None:
        """`yield_skips=True` yields a `SkippedScenario` in place of a skipped one, one item per scenario: a
        trainer batching them with the stream's batch size then consumes exactly the stream's chunks, so counting
        items gives the stream position to save for an exact resume (skips must not shift it)."""
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        self.stream, self.history, self.seed, self.ordered, self.sampling = stream, history, seed, ordered, sampling
        self.yield_skips = yield_skips
        self.skipped: Counter = Counter()  # per process: each DataLoader worker counts its own

    def set_epoch(self, epoch: int) -> None:
        self.stream.set_epoch(epoch)

    def __iter__(self) -> Iterator[WindowPair | SkippedScenario | SkippedSample]:
        for scenario in self.stream:
            if isinstance(scenario, SkippedSample):  # a corrupt sample (stream with yield_skips): pass it on
                yield scenario
                continue
            starts = draw_window_starts(scenario.num_native_steps, self.history,
                                        pair_rng(self.seed, self.stream.epoch, scenario), ordered=self.ordered,
                                        sampling=self.sampling)
            pair = None if starts is None else pair_at(scenario, starts[0], starts[1], self.history)
            if pair is not None:
                yield pair
                continue
            reason = "too short for two windows" if starts is None else "no agent valid over both windows"
            self.skipped[reason] += 1
            if self.yield_skips:
                yield SkippedScenario(scenario.scenario_id, reason)
