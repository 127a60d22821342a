"""The one way a reader says "this scenario cannot be converted": the run records the reason and goes on."""

from __future__ import annotations

import re


class SkipScenario(Exception):
    """Bad or unusable input; `reason` is a short machine-groupable label, `detail` the specifics."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class OutputConflict(RuntimeError):
    """The output folder holds shards of another recipe or other inputs: refuse to mix them."""


HORIZON_REASON = "longer than horizon"
_HORIZON_DETAIL = re.compile(r": (\d+) steps > --horizon \d+\Z")


def longer_than_horizon(where: str, native_steps: int, horizon: int) -> SkipScenario:
    """The skip of a scenario with more native steps than `--horizon`, worded alike for every dataset, so a run
    whose every scenario is too long can say so with the length (`native_steps_of`)."""
    return SkipScenario(HORIZON_REASON, f"{where}: {native_steps} steps > --horizon {horizon}")


def native_steps_of(detail: str) -> int | None:
    """The native length a `longer_than_horizon` detail names, or None."""
    match = _HORIZON_DETAIL.search(detail)
    return int(match.group(1)) if match else None
