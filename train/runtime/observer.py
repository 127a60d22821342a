"""Measurements the loop takes of the model every N steps, beside its losses (the representation probes).

Why a hook of the loop and not a separate job: a user watching a pre-training run wants representation quality on
the same axis as the loss, in the same metrics.csv and TensorBoard run, at step 0 (the random baseline) and every N
steps after. The loop calls an observer on the main process only, outside the timed data wait; other ranks go on
and wait at the next collective.
"""

from __future__ import annotations

from abc import ABC, abstractmethod


class StepObserver(ABC):
    """Called with the optimizer step at step 0 of a fresh run, every `every` steps and at the last step."""

    def __init__(self, every: int) -> None:
        if every < 1:
            raise ValueError(f"an observer's interval must be >= 1 step, got {every}")
        self.every = every

    def due(self, step: int, total_steps: int) -> bool:
        return step % self.every == 0 or step == total_steps

    @abstractmethod
    def observe(self, step: int) -> dict[str, float]:
        """Scalars to log at `step` (named as their metrics.csv columns)."""
