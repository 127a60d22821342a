"""The constant-velocity baseline: what a forecast is worth with no learning at all.

Every result table needs a floor that tells "learned something" from "learned nothing": each scored agent moves on
from its last observed position with the velocity between its last two observed history steps (at rest when it
was observed once). It is scored like a model (train/tasks/evaluate.py): the same scored set (scoring.py), agents
observed at least once in the `history_steps` steps ending at the current step (the backbones' keep rule), the
steps of its dataset's benchmark horizon after it (scoring.py; `future_steps` overrides it) with at least one valid
step, and the same metrics (metrics.py); each result names its set, dataset and horizon as `evaluate`'s do; the
K modes are K copies of the one trajectory with equal probabilities, so minADE/minFDE/MR are the same for K = 6
and K = 1. Distances do not depend on the frame, so it works in the scene frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from smartpretrain.schema import Scenario
from smartpretrain.schema.progress import progress_bar
from smartpretrain.train.data.downstream import future_steps_of
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.runtime.run_folder import RunFolder
from smartpretrain.train.tasks.metrics import ForecastMetrics
from smartpretrain.train.tasks.scoring import DEFAULT_SCORED_SET, benchmark_horizon_steps, scored_agents, scored_rule

CONSTANT_VELOCITY = "constant velocity"  # the row name in evaluation results and tables
NUM_MODES = 6


def history_window(scenario: Scenario, history_steps: int | None) -> np.ndarray:
    """Bool [T]: the steps a model with `history_steps` reads (None: every step up to the current one)."""
    steps = np.arange(scenario.valid.shape[1])
    first = 0 if history_steps is None else scenario.current_step - history_steps + 1
    return (steps >= first) & (steps <= scenario.current_step)


def constant_velocity_forecast(scenario: Scenario, rows: np.ndarray, future_steps: int,
                               history_steps: int | None = None) -> np.ndarray:
    """Positions [R, F, 2] (scene frame) of agents `rows` at steps current + 1 .. current + F, extrapolated from
    the last two steps each was observed at inside the history window (only steps <= current are read)."""
    window = history_window(scenario, history_steps)
    xy = scenario.position[rows, :, :2].astype(np.float64)
    out = np.zeros((rows.size, future_steps, 2))
    ahead = scenario.current_step + np.arange(1, future_steps + 1)
    for i, row in enumerate(rows):
        seen = np.flatnonzero(scenario.valid[row] & window)
        if seen.size == 0:
            raise ValueError(f"scenario {scenario.scenario_id}: track {scenario.track_id[row]} is not observed in "
                             f"its history window")
        last = seen[-1]
        velocity = (xy[i, last] - xy[i, seen[-2]]) / (last - seen[-2]) if seen.size > 1 else np.zeros(2)
        out[i] = xy[i, last] + velocity * (ahead - last)[:, None]
    return out


def scenario_targets(scenario: Scenario, rows: np.ndarray, future_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """True positions [R, F, 2] and validity [R, F] after the current step; steps past the data are invalid."""
    c, available = scenario.current_step, min(future_steps, future_steps_of(scenario))
    truth = np.zeros((rows.size, future_steps, 2))
    valid = np.zeros((rows.size, future_steps), dtype=bool)
    truth[:, :available] = scenario.position[rows, c + 1:c + 1 + available, :2]
    valid[:, :available] = scenario.valid[rows, c + 1:c + 1 + available]
    return truth, valid


def update_with_scenario(metrics: ForecastMetrics, scenario: Scenario, scored: str, history_steps: int | None,
                         future_steps: int | None) -> None:
    """Add one scenario's scored agents (those a model would score: module doc) to `metrics`."""
    horizon = benchmark_horizon_steps(scenario) if future_steps is None else future_steps
    if horizon < 1:
        return
    observed = (scenario.valid & history_window(scenario, history_steps)).any(axis=1)
    rows = np.flatnonzero(scored_agents(scenario, scored) & observed)
    if rows.size == 0:
        return
    truth, valid = scenario_targets(scenario, rows, horizon)
    keep = valid.any(axis=1)
    if not keep.any():
        return
    rows, truth, valid = rows[keep], truth[keep], valid[keep]
    pred = torch.from_numpy(constant_velocity_forecast(scenario, rows, horizon, history_steps))
    metrics.update(pred[:, None].expand(-1, NUM_MODES, -1, -1),
                   torch.full((rows.size, NUM_MODES), 1.0 / NUM_MODES, dtype=torch.float64),
                   torch.from_numpy(truth), torch.from_numpy(valid))


def evaluate_constant_velocity(shards: list[str], *, scored: str = DEFAULT_SCORED_SET,
                               history_steps: int | None = None, future_steps: int | None = None,
                               progress: bool = False) -> dict[str, dict[str, float | str]]:
    """{shard set: metrics} as `evaluate` returns them for a run (K = 6 and K = 1, what was scored, the dataset and
    its horizon; a set holding several datasets gives one result per dataset, keyed `SET [dataset]`)."""
    results: dict[str, dict[str, float | str]] = {}
    for source in shards:
        per_dataset: dict[str, tuple[ForecastMetrics, int, float, set[str], list[int]]] = {}
        stream = ShardStream([source], shuffle_buffer=1)
        with progress_bar(total=len(stream), desc=f"constant velocity {source}", unit="scen",
                          disable=not progress) as bar:
            for scenario in stream:
                if scenario.dataset not in per_dataset:
                    steps = benchmark_horizon_steps(scenario) if future_steps is None else future_steps
                    per_dataset[scenario.dataset] = (ForecastMetrics(), steps, round(steps * float(scenario.dt), 6),
                                                     set(), [0])
                metrics, steps, _, rules, count = per_dataset[scenario.dataset]
                update_with_scenario(metrics, scenario, scored, history_steps, steps)
                rules.add(scored_rule(scenario, scored))
                count[0] += 1
                bar.update(1)
        for dataset, (metrics, steps, seconds, rules, count) in per_dataset.items():
            key = source if len(per_dataset) == 1 else f"{source} [{dataset}]"
            results[key] = {**metrics.compute(), "scored": scored, "scored_agents": "; ".join(sorted(rules)),
                            "dataset": dataset, "horizon_s": seconds, "horizon_steps": steps,
                            "scenarios": count[0]}
    return results


def evaluate_like_run(run: str | Path | None, shards: list[str], *, scored: str = DEFAULT_SCORED_SET,
                      progress: bool = False) -> dict[str, dict[str, float | str]]:
    """The baseline with the history length of fine-tuning run `run` (None: every step up to the current one), at
    each dataset's benchmark horizon, as `evaluate` scores the run."""
    history = None
    if run is not None:
        history = RunFolder(run).read_config().get("history_steps")
    return evaluate_constant_velocity(shards, scored=scored, history_steps=history, progress=progress)


def current_speed(scenario: Scenario, rows: np.ndarray) -> np.ndarray:
    """Speed [R] in m/s of agents `rows` at the current step, from their last two observed history steps (0 when
    observed once): how fast the baseline's extrapolation goes, and how the demo picks moving agents to draw."""
    c = scenario.current_step
    out = np.zeros(rows.size)
    for i, row in enumerate(rows):
        seen = np.flatnonzero(scenario.valid[row, :c + 1])
        if seen.size > 1:
            step = scenario.position[row, seen[-1], :2] - scenario.position[row, seen[-2], :2]
            out[i] = float(np.linalg.norm(step)) / ((seen[-1] - seen[-2]) * scenario.dt)
    return out
