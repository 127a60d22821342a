"""The one way a reader says "this scenario cannot be converted": the run records the reason and goes on."""

from __future__ import annotations


class SkipScenario(Exception):
    """Bad or unusable input; `reason` is a short machine-groupable label, `detail` the specifics."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class OutputConflict(RuntimeError):
    """The output folder holds shards of another recipe or other inputs: refuse to mix them."""
