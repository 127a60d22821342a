"""Which agents a benchmark scores, read from the schema alone, the same for every backbone.

Scoring is a property of the data, not of a model: a backbone only says who each of its output rows is
(`agent_index`), and the scored set is looked up from the scenario by (scene, track id). So no backbone can score
the wrong agents, and the set is named in every evaluation result.

- `benchmark` (default): exactly each leaderboard's set — the focal agent where the scenario has one (AV1 AGENT,
  AV2 focal track: the single-agent motion-forecasting benchmarks the paper reports), otherwise the tracks the
  dataset asks to predict (category SCORED: WOMD tracks_to_predict).
- `multi-agent`: the focal agent and every SCORED track (AV2's multi-agent set: focal + scored tracks; AV1 and
  WOMD as above).

Lyft marks the agents its prediction challenge scored SCORED and has no focal agent; INTERACTION's single-agent
cases have the one `track_to_predict` focal, its multi-agent test cases and its recordings SCORED tracks
(convert/*: their converters), so the same two rules score each benchmark's set.

The horizon is the benchmark's too: each one scores a fixed time after the current step (`BENCHMARK_HORIZONS_S`:
the five benchmarks' published definitions; a dataset not listed: every step its scenarios have after the
current one), in steps of the scenario's own dt. A model that predicts less cannot be scored on it (the
evaluation refuses it, naming both); one that predicts more is scored on the benchmark's first steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from smartpretrain.schema import Scenario, TrackCategory

if TYPE_CHECKING:  # the CLI reads SCORED_SETS without importing torch
    from smartpretrain.train.backbones.base import AgentIndex

SCORED_SETS: tuple[str, ...] = ("benchmark", "multi-agent")
DEFAULT_SCORED_SET = "benchmark"
# Seconds after the current step each benchmark scores: AV1 3 s, AV2 6 s, WOMD 8 s, Lyft's prediction challenge
# 5 s (50 frames), INTERACTION 3 s.
BENCHMARK_HORIZONS_S = {"argoverse1": 3.0, "argoverse2": 6.0, "waymo": 8.0, "lyft": 5.0, "interaction": 3.0}


def benchmark_horizon_steps(scenario: Scenario) -> int:
    """Steps after the current step that the benchmark of `scenario`'s dataset scores (module doc)."""
    seconds = BENCHMARK_HORIZONS_S.get(scenario.dataset)
    if seconds is None:
        return int(scenario.num_native_steps - scenario.current_step - 1)
    return int(round(seconds / float(scenario.dt)))


def scored_rule(scenario: Scenario, which: str = DEFAULT_SCORED_SET) -> str:
    """Who the `which` set scores in `scenario`, in words (every evaluation result names it)."""
    has_focal = bool(scenario.is_focal.astype(bool).any())
    if which == "benchmark":
        return "the focal track" if has_focal else "the tracks marked SCORED"
    return "the focal track and the tracks marked SCORED" if has_focal else "the tracks marked SCORED"


def scored_agents(scenario: Scenario, which: str = DEFAULT_SCORED_SET) -> np.ndarray:
    """Bool [A]: the agents of `scenario` that the `which` set scores (module doc)."""
    focal = scenario.is_focal.astype(bool)
    listed = scenario.category == TrackCategory.SCORED
    if which == "benchmark":
        return focal.copy() if focal.any() else listed
    if which == "multi-agent":
        return focal | listed | (scenario.category == TrackCategory.FOCAL)
    raise ValueError(f"unknown scored set {which!r}; choose one of {', '.join(SCORED_SETS)}")


def scored_rows(index: AgentIndex, scenarios: Sequence[Scenario], which: str = DEFAULT_SCORED_SET) -> np.ndarray:
    """Bool [N] over a batch's embedding rows (named by `index`, scene b = scenarios[b]): rows the set scores."""
    per_scene = []
    for scenario in scenarios:
        chosen = scored_agents(scenario, which)
        per_scene.append({tid for tid, keep in zip(scenario.track_id, chosen.tolist()) if keep})
    scenes = index.scene.tolist()
    return np.array([tid in per_scene[b] for b, tid in zip(scenes, index.track_id)], dtype=bool)
