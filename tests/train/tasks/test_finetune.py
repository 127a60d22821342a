"""Fine-tuning from scratch and from a pre-trained encoder, evaluation against av2's metric functions, and
predictions to parquet + PNG — with the small test backbone on shards converted from generated AV2 data."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2_metrics
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.schema.shards import iter_scenarios
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.runtime.run_folder import load_checkpoint
from smartpretrain.train.tasks.finetune import FinetuneConfig, backbone_from_run, finetune
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})


@pytest.fixture(scope="module")
def shard_sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("finetune")
    out = {}
    for split, n, seed in (("train", 8, 21), ("val", 4, 900)):
        write_sample(root / "raw" / split, n, seed=seed, split=split, progress=False)
        items = discover(root / "raw" / split)[split]
        convert_split(items, root / "shards" / split, split, ConvertConfig("argoverse2", shard_size=4,
                                                                          track_filter="all"), progress=False)
        out[split] = str(root / "shards" / split)
    return out


def test_from_scratch_and_from_pretrained_encoder(shard_sets: dict[str, str], tmp_path: Path) -> None:
    scratch = finetune(FinetuneConfig(shards=[shard_sets["train"]], out=str(tmp_path / "scratch"), model="tiny10",
                                      epochs=1, batch_size=4, workers=0, device="cpu"), progress=False)
    assert scratch["steps"] == 2 and "init" not in scratch
    stored = json.loads((tmp_path / "scratch" / "config.json").read_text())
    assert stored["future_steps"] == 60 and stored["history_steps"] == 10  # AV2: 60 steps after the current one

    pretrain(PretrainConfig(shards=[shard_sets["train"]], out=str(tmp_path / "pre"), model="tiny10", epochs=1,
                            batch_size=4, workers=0, device="cpu"), progress=False)
    encoder = tmp_path / "encoder.pt"
    assert CliRunner().invoke(app, ["export-encoder", str(tmp_path / "pre"), "--out", str(encoder)]).exit_code == 0
    result = CliRunner().invoke(app, ["finetune", "--shards", shard_sets["train"], "--out", str(tmp_path / "ft"),
                                      "--init", str(encoder), "--max-steps", "1", "--batch-size", "4",
                                      "--workers", "0", "--device", "cpu", "--lr", "0", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "tensors loaded" in result.output
    report = json.loads((tmp_path / "ft" / "config.json").read_text())["init_report"]
    assert report["missing"] == ["decoder.bias", "decoder.weight"] and report["unexpected"] == []
    # lr 0: after one step the encoder still holds exactly the pre-trained weights (a 2-step run: the online
    # encoder, as export's "auto" picks when the EMA is still mostly its initialisation)
    pre = load_checkpoint(tmp_path / "pre")["model"]
    tuned = load_checkpoint(tmp_path / "ft")["model"]
    for key in ("encoder.0.weight", "encoder.2.bias"):
        assert torch.equal(tuned[key], pre[f"backbone.{key}"]), key


def test_eval_matches_av2_metrics_and_predict_writes_parquet(shard_sets: dict[str, str], tmp_path: Path) -> None:
    run = tmp_path / "run"
    finetune(FinetuneConfig(shards=[shard_sets["train"]], out=str(run), model="tiny10", epochs=2, batch_size=4,
                            workers=0, device="cpu", lr=5e-3), progress=False)
    out = tmp_path / "metrics.json"
    result = CliRunner().invoke(app, ["eval", str(run), "--shards", shard_sets["val"], "--out", str(out),
                                      "--no-progress", "--batch-size", "3"])
    assert result.exit_code == 0, result.output
    assert "| minADE |" in result.output
    assert f"| {run} | {shard_sets['val']} | argoverse2 | benchmark | 6 s | 6 |" in result.output
    ours = json.loads(out.read_text())[str(run)][shard_sets["val"]]
    assert (ours["scored"], ours["dataset"], ours["horizon_s"], ours["horizon_steps"]) == \
        ("benchmark", "argoverse2", 6.0, 60)
    assert ours["scored_agents"] == "the focal track" and ours["scenarios"] == 4
    if importlib.util.find_spec("tensorboard") is not None:  # the eval metrics beside the run's training curves
        from smartpretrain.train.runtime.metrics_sink import eval_tag
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        events = EventAccumulator(str(run / "tensorboard" / "eval"))
        events.Reload()
        steps = json.loads((run / "summary.json").read_text())["steps"]
        for name in ("minADE@6", "minFDE@6", "MR@6", "minFDE@1", "agents"):
            (scalar,) = events.Scalars(eval_tag(shard_sets["val"], name))
            assert scalar.step == steps and scalar.value == pytest.approx(ours[name], rel=1e-6), name

    # reference: every val scenario on its own, av2's functions on the scored agents, in the agent frame
    backbone = backbone_from_run(run)
    per_agent: dict[str, list[float]] = {"minADE@6": [], "minFDE@6": [], "MR@6": [], "minFDE@1": []}
    for sample in iter_scenarios(Path(shard_sets["val"])):
        batch = backbone.collate([backbone.featurize(sample.scenario)])
        with torch.no_grad():
            prediction = backbone(batch)
        truth, valid = backbone.targets(batch)
        # AV2's benchmark scores the focal track only, named by the source itself
        focal_id = sample.scenario.source_attributes["focal_track_id"]
        for row in [i for i, tid in enumerate(backbone.agent_index(batch).track_id) if tid == focal_id]:
            assert bool(valid[row].all())  # generated AV2 scored agents have full futures
            forecast, gt = prediction.trajectories[row].double().numpy(), truth[row].double().numpy()
            probs = prediction.probabilities[row].double().numpy()
            fde = av2_metrics.compute_fde(forecast, gt)
            best = int(np.argmin(fde))
            per_agent["minADE@6"].append(av2_metrics.compute_ade(forecast, gt)[best])
            per_agent["minFDE@6"].append(fde[best])
            per_agent["MR@6"].append(float(av2_metrics.compute_is_missed_prediction(forecast, gt)[best]))
            per_agent["minFDE@1"].append(fde[int(np.argmax(probs))])
    assert ours["agents"] == len(per_agent["minADE@6"]) > 0
    for name, values in per_agent.items():
        assert ours[name] == pytest.approx(float(np.mean(values)), abs=1e-5), name

    parquet, pngs = tmp_path / "pred.parquet", tmp_path / "png"
    sid = next(iter(iter_scenarios(Path(shard_sets["val"])))).scenario.scenario_id
    result = CliRunner().invoke(app, ["predict", str(run), "--shards", shard_sets["val"], "--out", str(parquet),
                                      "--png-dir", str(pngs), "--scenario", sid])
    assert result.exit_code == 0, result.output
    table = pq.read_table(parquet).to_pandas()
    modes, steps = backbone.num_modes, backbone.future_steps
    assert len(table) == ours["agents"] * modes * steps
    per_track = table.groupby(["scenario_id", "track_id", "mode"])["probability"].first()
    assert np.allclose(per_track.groupby(level=[0, 1]).sum(), 1.0, atol=1e-5)
    assert sorted(table["step"].unique()) == list(range(50, 50 + steps))  # AV2: current step 49
    assert (pngs / f"{sid}.png").read_bytes()[:4] == b"\x89PNG"
