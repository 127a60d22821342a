"""Evaluation and prediction with a fine-tuned backbone: metrics per shard set, predictions as parquet and PNGs.

Scored agents: a named set (scoring.py) with at least one valid future step within the horizon — by default
exactly each leaderboard's (AV1 AGENT, AV2 focal track, WOMD tracks_to_predict, Lyft's and INTERACTION's scored
agents); `multi-agent` adds AV2's scored tracks. The horizon is each dataset's benchmark horizon (scoring.py: AV1
3 s, AV2 6 s, WOMD 8 s, Lyft 5 s, INTERACTION 3 s), never the model's: a model that predicts less is refused,
one that predicts more is scored on the benchmark's steps. Every result names the set, who it scored, the
dataset, the horizon and the number of agents. Predictions and labels are compared in each agent's
frame (metrics are distances, so the frame does not change them); predictions written to parquet are mapped back
to the dataset's own map frame (origin added back).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from smartpretrain.schema import Scenario
from smartpretrain.schema.progress import progress_bar
from smartpretrain.train.backbones import Backbone
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.frames import to_scene_frame
from smartpretrain.train.tasks.finetune import backbone_from_run
from smartpretrain.train.tasks.metrics import ForecastMetrics
from smartpretrain.train.tasks.scoring import DEFAULT_SCORED_SET, benchmark_horizon_steps, scored_rows, scored_rule


def _batches(shards: list[str], batch_size: int) -> Iterator[list[Scenario]]:
    chunk: list[Scenario] = []
    for scenario in ShardStream(shards, shuffle_buffer=1):
        chunk.append(scenario)
        if len(chunk) == batch_size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


@torch.no_grad()
def _predict(backbone: Backbone, scenarios: Sequence[Scenario], device: torch.device) -> tuple[Any, Any]:
    batch = backbone.to_device(backbone.collate([backbone.featurize(s) for s in scenarios]), device)
    return batch, backbone(batch)


class EvaluationError(ValueError):
    """A set that cannot be scored as asked (no scored agent, a model that predicts less than the benchmark's
    horizon); the message names the set and why (the CLI prints it as one line)."""


@dataclass
class _DatasetScore:
    """The running metrics of one dataset of a shard set, and what the result says it scored."""

    horizon_steps: int
    horizon_s: float
    metrics: ForecastMetrics = field(default_factory=ForecastMetrics)
    rules: set[str] = field(default_factory=set)
    scenarios: int = 0


def _horizon_of(scenario: Scenario, backbone: Backbone, source: str) -> tuple[int, float]:
    """(steps, seconds) of the benchmark horizon of `scenario`'s dataset; a model that predicts less is refused."""
    steps = benchmark_horizon_steps(scenario)
    seconds = round(steps * float(scenario.dt), 6)
    if steps < 1:
        raise EvaluationError(f"{source}: {scenario.dataset} scenarios here have no step after the current one "
                              f"(a test split?): nothing to score")
    if backbone.future_steps < steps:
        model_s = round(backbone.future_steps * float(scenario.dt), 6)
        raise EvaluationError(
            f"{source}: the {scenario.dataset} benchmark scores {seconds:g} s ({steps} steps) after the current "
            f"step, this model predicts {model_s:g} s ({backbone.future_steps} steps): it cannot be scored on that "
            f"benchmark (fine-tune it with --future-steps {steps} or more)")
    return steps, seconds


def _score_batch(scores: dict[str, _DatasetScore], backbone: Backbone, scenarios: Sequence[Scenario],
                 device: torch.device, source: str, scored: str) -> None:
    """Add one batch's scored agents to their datasets' metrics, each at its benchmark's horizon."""
    for scenario in scenarios:
        if scenario.dataset not in scores:
            scores[scenario.dataset] = _DatasetScore(*_horizon_of(scenario, backbone, source))
        score = scores[scenario.dataset]
        score.scenarios += 1
        score.rules.add(scored_rule(scenario, scored))
    batch, prediction = _predict(backbone, scenarios, device)
    truth, valid = backbone.targets(batch)
    index = backbone.agent_index(batch)
    in_set = torch.from_numpy(scored_rows(index, scenarios, scored)).to(valid.device)
    row_dataset = np.array([scenarios[b].dataset for b in index.scene.tolist()], dtype=object)
    for dataset, score in scores.items():
        h = score.horizon_steps
        of_dataset = torch.from_numpy(row_dataset == dataset).to(valid.device)
        keep = in_set & of_dataset & valid[:, :h].any(dim=1)
        if bool(keep.any()):
            score.metrics.update(prediction.trajectories[keep][:, :, :h], prediction.probabilities[keep],
                                 truth[keep][:, :h], valid[keep][:, :h])


def evaluate(run: Path | str, shards: list[str], *, batch_size: int = 32, device: str = "cpu",
             progress: bool = True, scored: str = DEFAULT_SCORED_SET) -> dict[str, dict[str, Any]]:
    """minADE/minFDE/MR/brier-minFDE @6 and @1 for each shard set (keyed by how it was given; a set holding
    several datasets gives one result per dataset, keyed `SET [dataset]`), on the agents of the `scored` set
    (scoring.py) at each dataset's benchmark horizon. Each result names what it scored: `scored` (the set),
    `scored_agents` (who that is there), `dataset`, `horizon_s` / `horizon_steps`, `agents`, `scenarios`."""
    chosen = torch.device(device)
    backbone = backbone_from_run(run)
    backbone.to(chosen)
    results: dict[str, dict[str, Any]] = {}
    for source in shards:
        scores: dict[str, _DatasetScore] = {}
        total = len(ShardStream([source]))
        with progress_bar(total=total, desc=f"eval {source}", unit="scen", disable=not progress) as bar:
            for scenarios in _batches([source], batch_size):
                _score_batch(scores, backbone, scenarios, chosen, source, scored)
                bar.update(len(scenarios))
        if not scores:
            raise EvaluationError(f"{source}: no scenario to score (the set is empty)")
        for dataset, score in scores.items():
            key = source if len(scores) == 1 else f"{source} [{dataset}]"
            if score.metrics.count == 0:
                raise EvaluationError(f"{key}: no agent of the {scored} set has a valid future step within the "
                                      f"{score.horizon_s:g} s horizon in its {score.scenarios} {dataset} scenarios")
            results[key] = {**score.metrics.compute(), "scored": scored,
                            "scored_agents": "; ".join(sorted(score.rules)), "dataset": dataset,
                            "horizon_s": score.horizon_s, "horizon_steps": score.horizon_steps,
                            "scenarios": score.scenarios}
    return results


def format_table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    """A Markdown table of {run: {shard set: metrics}}: one row per run, shard set and K, naming what was scored."""
    lines = ["| run | shards | dataset | scored | horizon | K | minADE | minFDE | MR | brier-minFDE | agents |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for run, per_set in results.items():
        for source, values in per_set.items():
            for k in (6, 1):
                if f"minADE@{k}" not in values:
                    continue
                scored = values.get("scored", DEFAULT_SCORED_SET)
                horizon = f"{values['horizon_s']:g} s" if "horizon_s" in values else "?"
                lines.append(f"| {run} | {source} | {values.get('dataset', '?')} | {scored} | {horizon} | {k} | "
                             f"{values[f'minADE@{k}']:.3f} | {values[f'minFDE@{k}']:.3f} | "
                             f"{values[f'MR@{k}']:.3f} | {values[f'brier-minFDE@{k}']:.3f} | {values['agents']} |")
    return "\n".join(lines + compare_with_constant_velocity(results))


def compare_with_constant_velocity(results: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    """Lines saying how far each run's minFDE@6 is below (or above) the constant-velocity row on each shard set
    (none without that row): learning shows against that floor, whatever the data's size."""
    from smartpretrain.train.tasks.constant_velocity import CONSTANT_VELOCITY

    baseline = results.get(CONSTANT_VELOCITY, {})
    lines = []
    for run, per_set in results.items():
        for source, values in per_set.items():
            if run == CONSTANT_VELOCITY or source not in baseline:
                continue
            floor = baseline[source]["minFDE@6"]
            change = values["minFDE@6"] / floor - 1.0
            lines.append(f"{run} on {source}: minFDE@6 {values['minFDE@6']:.3f} m, {abs(change) * 100:.0f}% "
                         f"{'below' if change < 0 else 'above'} constant velocity ({floor:.3f} m)")
    return [""] + lines if lines else []


def predict(run: Path | str, shards: list[str], out: Path | str, *, batch_size: int = 32, device: str = "cpu",
            png_dir: Path | None = None, scenario_ids: Sequence[str] = (), png_limit: int = 0,
            progress: bool = True, scored: str = DEFAULT_SCORED_SET, png_min_speed: float = 0.0) -> dict[str, int]:
    """Predictions of every agent of the `scored` set to `out` (parquet: scenario_id, track_id, mode,
    probability, step, x, y in the dataset's map frame), and PNGs for `scenario_ids` (or the first `png_limit`
    scenarios with a scored agent at `png_min_speed` m/s or faster at the current step) to `png_dir`."""
    from smartpretrain.train.plots.predictions import draw_predictions
    from smartpretrain.train.tasks.constant_velocity import current_speed

    chosen = torch.device(device)
    backbone = backbone_from_run(run)
    backbone.to(chosen)
    columns: dict[str, list] = {n: [] for n in ("scenario_id", "track_id", "mode", "probability", "step", "x", "y")}
    wanted, drawn, agents = set(scenario_ids), 0, 0
    total = len(ShardStream(shards))
    with progress_bar(total=total, desc="predict", unit="scen", disable=not progress) as bar:
        for scenarios in _batches(shards, batch_size):
            batch, prediction = _predict(backbone, scenarios, chosen)
            index = backbone.agent_index(batch)
            in_set = scored_rows(index, scenarios, scored)
            traj = prediction.trajectories.cpu().double().numpy()  # [N, K, F, 2] agent frame
            prob = prediction.probabilities.cpu().double().numpy()
            origin, heading = index.origin.cpu().double().numpy(), index.heading.cpu().double().numpy()
            n, k, f, _ = traj.shape
            scene_xy = to_scene_frame(traj.reshape(n, k * f, 2), origin, heading).reshape(n, k, f, 2)
            scenes = index.scene.cpu().numpy()
            for row in np.flatnonzero(in_set):
                scenario = scenarios[int(scenes[row])]
                world = scene_xy[row] + scenario.origin[:2]
                agents += 1
                for mode in range(k):
                    columns["scenario_id"] += [scenario.scenario_id] * f
                    columns["track_id"] += [index.track_id[row]] * f
                    columns["mode"] += [mode] * f
                    columns["probability"] += [float(prob[row, mode])] * f
                    columns["step"] += list(range(scenario.current_step + 1, scenario.current_step + 1 + f))
                    columns["x"] += world[mode, :, 0].tolist()
                    columns["y"] += world[mode, :, 1].tolist()
            if png_dir is not None:
                for b, scenario in enumerate(scenarios):
                    rows = np.flatnonzero(in_set & (scenes == b))
                    fast = bool(rows.size) and current_speed(
                        scenario, np.flatnonzero(np.isin(scenario.track_id, [index.track_id[r] for r in rows]))
                    ).max() >= png_min_speed
                    if (scenario.scenario_id in wanted) or (not wanted and drawn < png_limit and fast):
                        draw_predictions(scenario, [index.track_id[r] for r in rows], scene_xy[rows], prob[rows],
                                         Path(png_dir) / f"{scenario.scenario_id}.png")
                        drawn += 1
            bar.update(len(scenarios))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table({"scenario_id": pa.array(columns["scenario_id"], pa.string()),
                      "track_id": pa.array(columns["track_id"], pa.string()),
                      "mode": pa.array(columns["mode"], pa.int8()),
                      "probability": pa.array(columns["probability"], pa.float32()),
                      "step": pa.array(columns["step"], pa.int16()),
                      "x": pa.array(columns["x"], pa.float64()), "y": pa.array(columns["y"], pa.float64())})
    tmp = out.with_name(f".{out.name}.tmp")
    pq.write_table(table, tmp)
    tmp.replace(out)
    missing = wanted - {sid for sid in columns["scenario_id"]}
    if missing:
        raise KeyError(f"scenarios not found in {shards} (or without scored agents): {sorted(missing)[:5]}")
    return {"agents": agents, "rows": table.num_rows, "pngs": drawn}
