"""`sp-train eval` names what it scored — the set, who that is, the dataset, the horizon, how many agents — and
scores each dataset at its own benchmark's horizon, on generated Lyft (the challenge's agents, marked SCORED by the
converter; 5 s) and INTERACTION (the benchmark's scored vehicles; 3 s) shards: a model that predicts 5 s is scored
on INTERACTION's first 3 s, one that predicts 3 s is refused on Lyft. The reference recomputes every metric from
the scenarios' own positions and categories, with the predictions taken back to the scene frame by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from smartpretrain.schema import TrackCategory
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.tasks.finetune import FinetuneConfig, backbone_from_run, finetune
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner, Result

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})


def sp_train(*args: str | Path) -> Result:
    return CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory, sp_convert) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("benchmarks")
    for args in (("sample", "lyft", "--out", root / "lyft", "--scenarios", 3, "--seed", 2, "-q"),
                 ("lyft", root / "lyft", "--map", root / "lyft" / "semantic_map" / "semantic_map.pb", "--horizon",
                  150, "--out", root / "shards", "--tracks", "all", "-q"),
                 ("sample", "interaction", "--out", root / "interaction", "--scenarios", 6, "--seed", 3, "--split",
                  "val", "-q"),
                 ("interaction", root / "interaction", "--out", root / "shards", "--tracks", "all", "-q")):
        result = sp_convert(*args)
        assert result.exit_code == 0, result.output
    return {"lyft": root / "shards" / "lyft" / "train", "interaction": root / "shards" / "interaction" / "val",
            "both": root / "shards"}


@pytest.fixture(scope="module")
def runs(sets: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny model fine-tuned on each (its future from the data: Lyft 50 steps, INTERACTION 30)."""
    root = tmp_path_factory.mktemp("benchmark-runs")
    out = {}
    for name in ("lyft", "interaction"):
        out[name] = root / name
        finetune(FinetuneConfig(shards=[str(sets[name])], out=str(out[name]), model="tiny10", max_steps=2,
                                batch_size=2, workers=0, device="cpu", lr=5e-3), progress=False)
    return out


def reference(run: Path, shards: Path, horizon: int) -> dict[str, float]:
    """minFDE@6, minADE@6 and the agent count over the benchmark set — the tracks the converter marked SCORED
    (neither dataset here has a focal track) — at `horizon` steps, from the scenarios themselves."""
    backbone = backbone_from_run(run)
    fde, ade = [], []
    (shard_set,) = ShardSet.resolve(shards)
    for sample in shard_set.iter_samples():
        scenario = sample.scenario
        assert not scenario.is_focal.any()
        batch = backbone.collate([backbone.featurize(scenario)])
        with torch.no_grad():
            prediction = backbone(batch)
        index = backbone.agent_index(batch)
        c = scenario.current_step
        for row, track in enumerate(index.track_id):
            a = scenario.track_id.index(track)
            if scenario.category[a] != TrackCategory.SCORED:
                continue
            steps = np.arange(c + 1, min(c + 1 + horizon, scenario.num_native_steps))
            valid = scenario.valid[a, steps]
            if not valid.any():
                continue
            local = prediction.trajectories[row, :, :horizon].double().numpy()  # [K, h, 2] agent frame
            h = float(index.heading[row])
            rotation = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
            scene = local[:, :len(steps)] @ rotation.T + index.origin[row].double().numpy()
            truth = scenario.position[a, steps, :2]
            distance = np.linalg.norm(scene - truth, axis=-1)  # [K, steps]
            last = int(np.flatnonzero(valid)[-1])
            best = int(np.argmin(distance[:, last]))
            fde.append(distance[best, last])
            ade.append(distance[best, valid].mean())
    return {"minFDE@6": float(np.mean(fde)), "minADE@6": float(np.mean(ade)), "agents": len(fde)}


def test_eval_names_and_scores_each_benchmark_at_its_own_horizon(sets: dict[str, Path], runs: dict[str, Path],
                                                                 tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    result = sp_train("eval", runs["lyft"], "--shards", sets["lyft"], "--shards", sets["interaction"], "--shards",
                      sets["both"], "--out", out, "--no-progress", "--no-tensorboard")
    assert result.exit_code == 0, result.output
    found = json.loads(out.read_text())[str(runs["lyft"])]
    expected = {"lyft": (5.0, 50), "interaction": (3.0, 30)}
    for dataset, (seconds, steps) in expected.items():
        ours = found[str(sets[dataset])]
        assert (ours["dataset"], ours["scored"], ours["horizon_s"], ours["horizon_steps"]) == \
            (dataset, "benchmark", seconds, steps)
        assert ours["scored_agents"] == "the tracks marked SCORED"
        ref = reference(runs["lyft"], sets[dataset], steps)
        assert ours["agents"] == ref["agents"] > 0
        for name in ("minFDE@6", "minADE@6"):
            assert ours[name] == pytest.approx(ref[name], abs=1e-4), (dataset, name)
        # a folder holding both sets: one result per dataset, the same as each set's own
        mixed = found[f"{sets['both']} [{dataset}]"]
        assert mixed == {k: pytest.approx(v, rel=1e-9) if isinstance(v, float) else v for k, v in ours.items()}
        assert f"| {runs['lyft']} | {sets[dataset]} | {dataset} | benchmark | {seconds:g} s | 6 |" in result.stdout


def test_a_model_that_predicts_less_than_the_benchmark_horizon_is_refused(sets: dict[str, Path],
                                                                         runs: dict[str, Path]) -> None:
    result = sp_train("eval", runs["interaction"], "--shards", sets["lyft"], "--no-progress", "--no-tensorboard")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = result.stderr.strip().splitlines()
    assert line == (f"error: {sets['lyft']}: the lyft benchmark scores 5 s (50 steps) after the current step, this "
                    f"model predicts 3 s (30 steps): it cannot be scored on that benchmark (fine-tune it with "
                    f"--future-steps 50 or more)")


@pytest.fixture(scope="module")
def womd(tmp_path_factory: pytest.TempPathFactory, sp_convert) -> Path:
    """Generated WOMD shards (91 steps at 10 Hz, current step 10: 8 s after it)."""
    root = tmp_path_factory.mktemp("womd")
    for args in (("sample", "waymo", "--out", root / "raw", "--scenarios", 4, "--seed", 4, "--split", "training",
                  "-q"),
                 ("waymo", root / "raw", "--out", root / "shards", "--tracks", "all", "-q")):
        result = sp_convert(*args)
        assert result.exit_code == 0, result.output
    return root / "shards" / "waymo" / "training"


def test_an_av2_model_on_womd_is_refused_and_a_womd_model_is_scored_at_each_benchmarks_horizon(
        womd: Path, run_shards: Path, tmp_path: Path) -> None:
    """The issue's case: an AV2-trained model (6 s) evaluated on WOMD was reported as "benchmark" minFDE at 6 s;
    WOMD's benchmark scores 8 s. A model that predicts 8 s is scored at 8 s on WOMD and at 6 s on AV2."""
    av2_run, womd_run = tmp_path / "av2", tmp_path / "womd"
    for run, shards in ((av2_run, run_shards), (womd_run, womd)):
        finetune(FinetuneConfig(shards=[str(shards)], out=str(run), model="tiny10", max_steps=1, batch_size=2,
                                workers=0, device="cpu"), progress=False)
    result = sp_train("eval", av2_run, "--shards", womd, "--no-progress", "--no-tensorboard")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith(f"error: {womd}: the waymo benchmark scores 8 s (80 steps) after the current step, this "
                           f"model predicts 6 s (60 steps)"), line

    out = tmp_path / "eval.json"
    result = sp_train("eval", womd_run, "--shards", womd, "--shards", run_shards, "--out", out, "--no-progress",
                      "--no-tensorboard")
    assert result.exit_code == 0, result.output
    found = json.loads(out.read_text())[str(womd_run)]
    assert (found[str(womd)]["dataset"], found[str(womd)]["horizon_s"], found[str(womd)]["horizon_steps"]) == \
        ("waymo", 8.0, 80)
    assert (found[str(run_shards)]["dataset"], found[str(run_shards)]["horizon_s"],
            found[str(run_shards)]["horizon_steps"]) == ("argoverse2", 6.0, 60)
    assert found[str(womd)]["scored_agents"] == "the tracks marked SCORED"  # tracks_to_predict
    assert found[str(run_shards)]["scored_agents"] == "the focal track"
    assert f"| {womd_run} | {womd} | waymo | benchmark | 8 s | 6 |" in result.stdout
    assert f"| {womd_run} | {run_shards} | argoverse2 | benchmark | 6 s | 6 |" in result.stdout


def test_a_whole_lyft_scene_is_scored_at_the_challenges_5_s_not_at_its_own_length(
        sets: dict[str, Path], runs: dict[str, Path], sp_convert, tmp_path: Path) -> None:
    """`--cut scene` keeps all 248 frames (148 steps after the current one): the challenge still scores 5 s, the
    same agents and the same metrics as its own 100 + 50 frame cut (a horizon read from the data would ask 14.8 s
    of a 5 s model and refuse it)."""
    raw = sets["lyft"].parents[2] / "lyft"
    result = sp_convert("lyft", raw, "--map", raw / "semantic_map" / "semantic_map.pb", "--cut", "scene",
                        "--horizon", 300, "--out", tmp_path / "shards", "--tracks", "all", "-q")
    assert result.exit_code == 0, result.output
    whole = tmp_path / "shards" / "lyft" / "train"
    out = tmp_path / "eval.json"
    result = sp_train("eval", runs["lyft"], "--shards", whole, "--shards", sets["lyft"], "--out", out,
                      "--no-progress", "--no-tensorboard")
    assert result.exit_code == 0, result.output
    found = json.loads(out.read_text())[str(runs["lyft"])]
    ours, cut = found[str(whole)], found[str(sets["lyft"])]
    assert (ours["horizon_s"], ours["horizon_steps"], ours["agents"]) == (5.0, 50, cut["agents"])
    for name in ("minFDE@6", "minADE@6", "MR@6"):
        assert ours[name] == pytest.approx(cut[name], abs=1e-4), name
