"""Downstream samples: converted scenarios as they are, the dataset's own split into history and future.

What fine-tuning trains on, and what an objective that pre-trains on whole scenarios (Forecast-MAE's MAE,
train/mae/objective.py) reads: one item per scenario of the stream, a scenario without any step after its current
one (a test split) marked as skipped rather than dropped, so that the loop's count of consumed scenarios stays
exact.
"""

from __future__ import annotations

from collections.abc import Iterator

from smartpretrain.schema import Scenario
from smartpretrain.train.data.pairs import SkippedScenario
from smartpretrain.train.data.stream import ShardStream, SkippedSample
from torch.utils.data import IterableDataset


def future_steps_of(scenario: Scenario) -> int:
    """Native steps after the current step (AV1 30, AV2 60, WOMD 80; 0 for a test split)."""
    return scenario.num_native_steps - scenario.current_step - 1


class DownstreamSamples(IterableDataset):
    """Scenarios of a ShardStream as they are (one item per scenario; test-split ones are marked skipped)."""

    def __init__(self, stream: ShardStream) -> None:
        self.stream = stream

    def set_epoch(self, epoch: int) -> None:
        self.stream.set_epoch(epoch)

    def __iter__(self) -> Iterator[Scenario | SkippedScenario | SkippedSample]:
        for scenario in self.stream:
            if isinstance(scenario, SkippedSample):  # a corrupt sample the stream skipped: the loop counts it
                yield scenario
            elif future_steps_of(scenario) < 1:
                yield SkippedScenario(scenario.scenario_id, "no future steps (no label)")
            else:
                yield scenario
