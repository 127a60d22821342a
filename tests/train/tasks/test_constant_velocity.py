"""The constant-velocity baseline (`sp-train eval --constant-velocity`) against hand-computed cases, and its row in
the comparison table next to a fine-tuned run scored on the same agents."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.schema import SCHEMA_VERSION, TrackCategory, encode
from smartpretrain.schema.setio import SetWriter, sample_key
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.tasks.constant_velocity import (
    CONSTANT_VELOCITY,
    current_speed,
    evaluate_constant_velocity,
    update_with_scenario,
)
from smartpretrain.train.tasks.evaluate import compare_with_constant_velocity, predict
from smartpretrain.train.tasks.finetune import FinetuneConfig, finetune
from smartpretrain.train.tasks.metrics import ForecastMetrics
from synthetic_shards import synthetic_scenario
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})


def hand_scenario(index: int = 0):
    """Four agents, dt 0.1 s, current step 4, 5 future steps (steps 0..9), every agent scored:
    a: 1 m/step along x for all 10 steps (constant velocity: error 0);
    b: 1 m/step along x up to the current step, then stands still at x = 4 (errors 1..5 m: ADE 3, FDE 5);
    c: observed once (step 4, at y = 7) and still there after (at rest: error 0);
    d: seen at steps 0 and 2 only, (0, 0) and (2, 2), then at (5, 5) at every future step (last seen at step 2
       with velocity (1, 1)/step: predicted (2 + k, 2 + k) at step 2 + k, k = 3..7; errors 0, sqrt 2 .. 4 sqrt 2)."""
    s = synthetic_scenario(index, horizon=12)
    steps = np.arange(12, dtype=np.float32)
    position = np.zeros((4, 12, 3), dtype=np.float32)
    valid = np.zeros((4, 12), dtype=bool)
    position[0, :, 0] = steps
    position[1, :, 0] = np.minimum(steps, 4)
    position[2, :, 1] = 7
    position[3, [0, 2], :2] = [[0, 0], [2, 2]]
    position[3, 5:10, :2] = 5
    valid[0, :10] = valid[1, :10] = True
    valid[2, 4:10] = True
    valid[3, [0, 2]] = True
    valid[3, 5:10] = True
    s.num_native_steps, s.current_step = 10, 4
    s.position, s.valid = position, valid
    s.heading = np.zeros((4, 12), dtype=np.float32)
    s.velocity = np.zeros((4, 12, 2), dtype=np.float32)
    s.size = np.zeros((4, 12, 3), dtype=np.float32)
    s.track_id = ["a", "b", "c", "d"]
    s.agent_type = np.ones(4, dtype=np.uint8)
    s.category = np.full(4, TrackCategory.SCORED, dtype=np.uint8)
    s.is_ego = np.array([True, False, False, False])
    s.is_focal = s.is_interest = np.zeros(4, dtype=bool)
    s.difficulty = np.zeros(4, dtype=np.uint8)
    s.heading_valid = s.velocity_valid = valid.copy()
    return s


def per_agent(scenario, history_steps=None) -> dict[str, float]:
    metrics = ForecastMetrics(ks=(6,))
    update_with_scenario(metrics, scenario, "benchmark", history_steps, None)
    return metrics.compute()


def test_hand_computed_errors() -> None:
    scenario = hand_scenario()
    d_errors = np.sqrt(2) * np.array([0, 1, 2, 3, 4])  # d: predicted (5..9, 5..9) vs truth (5, 5) at steps 5..9
    ade = (0 + 3 + 0 + d_errors.mean()) / 4
    fde = (0 + 5 + 0 + d_errors[-1]) / 4
    got = per_agent(scenario)
    assert got["agents"] == 4
    assert got["minADE@6"] == pytest.approx(ade) and got["minFDE@6"] == pytest.approx(fde)
    assert got["MR@6"] == pytest.approx(2 / 4)  # b (5 m) and d (5.66 m) miss the 2 m threshold
    # a 2-step history window (steps 3, 4) does not see d: a model with that history could not predict it
    short = per_agent(scenario, history_steps=2)
    assert short["agents"] == 3 and short["minFDE@6"] == pytest.approx(5 / 3)


def test_constant_velocity_agent_scores_zero_and_future_is_not_read() -> None:
    scenario = hand_scenario()
    scenario.valid[1:] = False  # agent a alone
    got = per_agent(scenario)
    assert got["agents"] == 1 and got["minFDE@6"] == 0 and got["minADE@6"] == 0 and got["MR@6"] == 0
    # moving the future elsewhere changes the error but never the forecast: the past alone decides it
    scenario.position[0, 5:, 1] = 3.0
    assert per_agent(scenario)["minFDE@6"] == pytest.approx(3.0)


def test_current_speed_from_history_and_dt() -> None:
    speed = current_speed(hand_scenario(), np.arange(4))
    np.testing.assert_allclose(speed, [10.0, 10.0, 0.0, np.sqrt(2) * 10.0])  # (2, 2) m over two 0.1 s steps


def write_set(folder: Path, scenarios: list) -> str:
    writer = SetWriter(folder, 2)
    for s in scenarios:
        writer.add(sample_key(s.dataset, s.split, s.scenario_id), encode(s, "blosc2-zstd"))
    writer.finish({"format": "smartpretrain.shards", "schema_version": SCHEMA_VERSION, "codec": "blosc2-zstd",
                   "dataset": "synthetic",
                   "split": "train", "converter": {"track_filter": "all", "map_spacing_m": 1.0, "shard_size": 2,
                                                   "codec": "blosc2-zstd"}})
    return str(folder)


def test_cli_without_runs(tmp_path: Path) -> None:
    shards = write_set(tmp_path / "set", [hand_scenario(0), hand_scenario(1)])
    out = tmp_path / "cv.json"
    result = CliRunner().invoke(app, ["eval", "--constant-velocity", "--shards", shards, "--out", str(out),
                                      "--no-progress"])
    assert result.exit_code == 0, result.output
    assert f"| {CONSTANT_VELOCITY} | {shards} | synthetic | benchmark | 0.5 s | 6 |" in result.output
    values = json.loads(out.read_text())[CONSTANT_VELOCITY][shards]
    assert values["agents"] == 8 and values["minFDE@6"] == pytest.approx((5 + 4 * np.sqrt(2)) / 4)
    refused = CliRunner().invoke(app, ["eval", "--shards", shards, "--no-progress"])
    assert refused.exit_code == 2 and "--constant-velocity" in refused.output  # a usage error, no traceback


@pytest.fixture(scope="module")
def av2_sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("cv")
    out = {}
    for split, n, seed in (("train", 4, 31), ("val", 4, 901)):
        write_sample(root / "raw" / split, n, seed=seed, split=split, progress=False)
        convert_split(discover(root / "raw" / split)[split], root / "shards" / split, split,
                      ConvertConfig("argoverse2", shard_size=4, track_filter="all"), progress=False)
        out[split] = str(root / "shards" / split)
    return out


@pytest.fixture(scope="module")
def tiny_run(av2_sets: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("cv-run") / "run"
    finetune(FinetuneConfig(shards=[av2_sets["train"]], out=str(run), model="tiny10", max_steps=1, batch_size=4,
                            workers=0, device="cpu"), progress=False)
    return run


def test_predict_draws_only_scenes_with_a_fast_scored_agent(av2_sets: dict[str, str], tiny_run: Path,
                                                            tmp_path: Path) -> None:
    speeds = {}
    for scenario in ShardStream([av2_sets["val"]], shuffle_buffer=1):  # the focal agent's speed, by hand
        focal = int(np.flatnonzero(scenario.is_focal)[0])
        c = scenario.current_step
        step = scenario.position[focal, c, :2] - scenario.position[focal, c - 1, :2]
        speeds[scenario.scenario_id] = float(np.hypot(*step)) / scenario.dt
    threshold = sorted(speeds.values())[1] + 1e-6  # the two slowest scenes are left out
    counts = predict(tiny_run, [av2_sets["val"]], tmp_path / "p.parquet", png_dir=tmp_path / "png", png_limit=10,
                     png_min_speed=threshold, progress=False)
    drawn = {p.stem for p in (tmp_path / "png").glob("*.png")}
    assert counts["pngs"] == len(drawn) == 2 and drawn == {s for s, v in speeds.items() if v >= threshold}


def test_row_next_to_a_run_scores_the_same_agents(av2_sets: dict[str, str], tiny_run: Path, tmp_path: Path) -> None:
    run = tiny_run
    out = tmp_path / "eval.json"
    result = CliRunner().invoke(app, ["eval", str(run), "--constant-velocity", "--shards", av2_sets["val"],
                                      "--scored", "multi-agent", "--out", str(out), "--no-progress",
                                      "--no-tensorboard"])
    assert result.exit_code == 0, result.output
    table = json.loads(out.read_text())
    model, cv = table[str(run)][av2_sets["val"]], table[CONSTANT_VELOCITY][av2_sets["val"]]
    assert cv["agents"] == model["agents"] > 4  # focal + scored tracks, as the model was scored on
    # the run's history (10 steps) decides the baseline's agents; the horizon is the benchmark's, as the model's
    assert cv == evaluate_constant_velocity([av2_sets["val"]], scored="multi-agent", history_steps=10)[
        av2_sets["val"]]
    assert cv["horizon_steps"] == model["horizon_steps"] == 60 and cv["dataset"] == model["dataset"] == "argoverse2"
    assert evaluate_constant_velocity([av2_sets["val"]], scored="multi-agent", history_steps=10, future_steps=30)[
        av2_sets["val"]]["minFDE@6"] < cv["minFDE@6"]  # 3 s ahead is closer than 6 s
    change = model["minFDE@6"] / cv["minFDE@6"] - 1
    line = f"{run} on {av2_sets['val']}: minFDE@6 {model['minFDE@6']:.3f} m, {abs(change) * 100:.0f}% " \
           f"{'below' if change < 0 else 'above'} constant velocity ({cv['minFDE@6']:.3f} m)"
    assert line in result.output


def test_comparison_lines() -> None:
    results = {"good": {"val": {"minFDE@6": 2.0}}, "bad": {"val": {"minFDE@6": 6.0}, "other": {"minFDE@6": 1.0}},
               CONSTANT_VELOCITY: {"val": {"minFDE@6": 4.0}}}
    lines = compare_with_constant_velocity(results)
    assert lines == ["", "good on val: minFDE@6 2.000 m, 50% below constant velocity (4.000 m)",
                     "bad on val: minFDE@6 6.000 m, 50% above constant velocity (4.000 m)"]
    assert compare_with_constant_velocity({"good": results["good"]}) == []
