"""Who a case scores and whom it is centred on: the prediction benchmark's rules in schema terms.

The benchmark's test files mark `track_to_predict` (the targets) and `interesting_agent` (the case's "ego", one
per case). In the multi-agent tracks the targets include the interesting agent "for data alignment" but every
metric excludes it (INTERPRET multi-agent README), so the scored set is the targets without it; in the
single-agent tracks each case has one target, which becomes the focal agent (AV2's single-agent convention, so
`sp-train eval`'s `benchmark` set scores exactly it). Train/val files and the recordings carry neither column;
there the benchmark's labelling rule is applied ("all target agents are fully observable in the 1+3 seconds",
"only vehicles are selected"): every vehicle observed on every step of the case is scored. The interesting agent
is `is_interest`; INTERACTION has no recording vehicle, so no track is the ego.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.schema import TrackCategory

SCORED_BY_COLUMN = "track_to_predict"
SCORED_WITHOUT_EGO = "track_to_predict without the interesting agent"
SCORED_COMPLETE_VEHICLES = "vehicles observed on every step"


@dataclass(frozen=True)
class Roles:
    category: np.ndarray  # [A] TrackCategory
    is_focal: np.ndarray  # [A] bool
    is_interest: np.ndarray  # [A] bool
    rule: str  # which scored-set rule applied (recorded in source_attributes)


def case_roles(split: str, is_vehicle: np.ndarray, complete: np.ndarray, to_predict: np.ndarray | None,
               interesting: np.ndarray | None) -> Roles:
    """The categories and flags of a case's tracks (module doc). `to_predict` / `interesting`: per track, where
    the file has the columns."""
    num = len(is_vehicle)
    is_focal = np.zeros(num, dtype=bool)
    interest = np.zeros(num, dtype=bool) if interesting is None else interesting.astype(bool)
    if to_predict is None:
        scored, rule = is_vehicle & complete, SCORED_COMPLETE_VEHICLES
    elif "single-agent" in split:
        scored, rule = to_predict.astype(bool), SCORED_BY_COLUMN
        if scored.sum() == 1:
            is_focal, scored = scored, np.zeros(num, dtype=bool)
    else:
        scored, rule = to_predict.astype(bool) & ~interest, SCORED_WITHOUT_EGO
    category = np.full(num, TrackCategory.UNSCORED, dtype=np.uint8)
    category[scored] = TrackCategory.SCORED
    category[is_focal] = TrackCategory.FOCAL
    return Roles(category, is_focal, interest, rule)


def origin_track(valid_now: np.ndarray, roles: Roles, where: str) -> int:
    """The track the case is centred on at its current step: the focal agent, else the interesting agent (both
    named by the source), else the first track observed then (row order). Never the scored set's, which is
    defined by the future: the origin must not tell a model which agent stays in the scene."""
    for candidates in (roles.is_focal, roles.is_interest, valid_now):
        chosen = np.flatnonzero(candidates & valid_now)
        if len(chosen):
            return int(chosen[0])
    raise SkipScenario("no track at the current step", where)
