"""`sp-train` end to end with Forecast-MAE (`forecast_mae32`) on tiny generated AV2 shards: pre-train with the MAE
objective → export the encoder → fine-tune from it → evaluate → predict (SmartPretrain's flow is the contract's,
../test_backbone_contract.py); an MAE run resumed mid-way gives the same losses and weights as an uninterrupted
one; `--objective mae` with a backbone without tokens is refused before any run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.cli import app
from smartpretrain.train.runtime.run_folder import load_checkpoint
from smartpretrain.train.tasks.export import read_encoder
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from typer.testing import CliRunner

RUNNER = CliRunner(env={"COLUMNS": "400"})
COMMON = ["--model", "forecast_mae32", "--batch-size", "2", "--workers", "0", "--device", "cpu", "--no-progress",
          "--log-every", "1"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("fmae-cli")
    write_sample(root / "raw" / "train", 6, seed=3, progress=False)
    write_sample(root / "raw" / "val", 2, seed=900, progress=False, split="val")
    for split in ("train", "val"):
        items = discover(root / "raw" / split)[split]
        config = ConvertConfig("argoverse2", shard_size=3, track_filter="all")
        convert_split(items, root / "shards" / split, split, config, progress=False)
    return {"train": str(root / "shards" / "train"), "val": str(root / "shards" / "val")}


def invoke(*args: str) -> str:
    result = RUNNER.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.output


def losses(run: Path, key: str) -> list[float]:
    with (run / "metrics.csv").open() as f:
        return [float(r[key]) for r in csv.DictReader(f)]


def test_mae_pretrain_export_finetune_eval_predict(shards: dict[str, str], tmp_path: Path) -> None:
    """The MAE objective's path through the command line (SmartPretrain's is the contract's, for every family)."""
    run, encoder, ft = tmp_path / "pt", tmp_path / "encoder.pt", tmp_path / "ft"
    invoke("pretrain", "--shards", shards["train"], "--out", str(run), "--objective", "mae", "--max-steps", "2",
           *COMMON)
    stored = json.loads((run / "config.json").read_text())
    assert stored["objective"] == "mae"
    assert len(losses(run, "future_loss")) == 2
    assert stored["model_options"]["future_steps"] == 60  # from the data: the MAE reconstructs futures
    assert all(v > 0 for k in ("history_loss", "lane_loss") for v in losses(run, k))
    refused = RUNNER.invoke(app, ["export-encoder", str(run), "--out", str(encoder), "--branch", "momentum"])
    assert refused.exit_code != 0 and "no momentum branch" in refused.output
    drawn = RUNNER.invoke(app, ["show-reconstruction", str(run), "--out", str(tmp_path / "recon.png")])
    assert drawn.exit_code == 1 and "--objective mae" in drawn.output
    out = invoke("export-encoder", str(run), "--out", str(encoder))
    payload = read_encoder(encoder)
    assert payload["objective"] == "mae" and payload["model"] == "forecast_mae32"
    checkpoint = load_checkpoint(run)["model"]
    for name, value in payload["state_dict"].items():
        assert torch.equal(value, checkpoint["backbone." + name]), name
    assert not any(k.startswith(("decoder.", "dense_predictor.", "future_embed.")) for k in payload["state_dict"])
    assert "encoder of step 2" in out
    invoke("finetune", "--init", str(encoder), "--shards", shards["train"], "--out", str(ft), "--max-steps", "2",
           "--batch-size", "2", "--workers", "0", "--device", "cpu", "--no-progress")
    summary = json.loads((ft / "summary.json").read_text())
    assert summary["finished"]
    assert sorted(json.loads((ft / "config.json").read_text())["init_report"]["missing"]) == sorted(
        k for k in torch.load(ft / "checkpoints" / "last.pt", weights_only=True)["model"]
        if k.startswith(("decoder.", "dense_predictor.")))
    table = invoke("eval", str(ft), "--shards", shards["val"], "--out", str(tmp_path / "eval.json"),
                   "--no-progress")
    result = json.loads((tmp_path / "eval.json").read_text())[str(ft)][shards["val"]]
    assert result["minFDE@6"] > 0 and "minFDE" in table
    predicted = invoke("predict", str(ft), "--shards", shards["val"], "--out", str(tmp_path / "p.parquet"),
                       "--png-dir", str(tmp_path / "png"), "--png-limit", "1")
    assert "2 agents" in predicted and len(list((tmp_path / "png").glob("*.png"))) == 1


def mae_config(shards: dict[str, str], out: Path) -> PretrainConfig:
    return PretrainConfig(shards=[shards["train"]], out=str(out), model="forecast_mae32", objective="mae", epochs=2,
                          batch_size=2, workers=0, device="cpu", log_every=1, checkpoint_every=2, seed=3)


def test_mae_resume_gives_the_same_losses(shards: dict[str, str], tmp_path: Path) -> None:
    straight, split = tmp_path / "straight", tmp_path / "split"
    pretrain(mae_config(shards, straight), progress=False)
    first = pretrain(mae_config(shards, split), stop_after_steps=4, progress=False)
    assert first["steps"] == 4 and not first["finished"]
    second = pretrain(mae_config(shards, split), resume=split, progress=False)
    assert second["steps"] == 6 and second["finished"]
    for key in ("loss", "future_loss", "history_loss", "lane_loss"):
        assert losses(split, key) == pytest.approx(losses(straight, key), rel=1e-5), key
    a, b = load_checkpoint(straight)["model"], load_checkpoint(split)["model"]
    for name in a:
        assert torch.allclose(a[name], b[name], atol=1e-6), name


def test_mae_on_a_backbone_without_tokens_is_refused(shards: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "refused"
    result = RUNNER.invoke(app, ["pretrain", "--shards", shards["train"], "--out", str(out), "--objective", "mae",
                                 "--model", "hivt64", "--max-steps", "1", "--device", "cpu", "--no-progress"])
    assert result.exit_code == 1
    assert "hivt64" in result.output and "MaskedTokenBackbone" in result.output and "Traceback" not in result.output
    assert not out.exists()
    wrong = RUNNER.invoke(app, ["pretrain", "--shards", shards["train"], "--out", str(out), "--objective", "nope"])
    assert wrong.exit_code != 0 and "--objective" in wrong.output


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_rank(rank: int, world: int, port: int, shards: dict[str, str], out: str) -> None:
    import os

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    config = PretrainConfig(**{**mae_config(shards, Path(out)).__dict__, "epochs": 1, "batch_size": 1})
    summary = pretrain(config, progress=False)
    Path(out, f"rank{rank}.json").write_text(json.dumps(summary))


def test_mae_under_ddp_two_processes(shards: dict[str, str], tmp_path: Path) -> None:
    """Every trained parameter is in each step's graph (DDP without find_unused_parameters would stop otherwise)."""
    import torch.multiprocessing as mp

    out = tmp_path / "ddp"
    mp.spawn(_ddp_rank, args=(2, _free_port(), shards, str(out)), nprocs=2, join=True)
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["steps"] for r in ranks] == [3, 3] and all(r["finished"] for r in ranks)
    assert len(losses(out, "future_loss")) == 3


def test_models_lists_the_presets_and_the_official_recipe() -> None:
    from smartpretrain.train.backbones import recipe

    out = invoke("models")
    assert "forecast_mae: 1,923,357 parameters" in out and "forecast_mae32: 161,813 parameters" in out
    finetune = recipe("forecast_mae32", "finetune")
    assert (finetune.epochs, finetune.lr, finetune.weight_decay, finetune.warmup_epochs, finetune.final_lr) == (
        60, 1e-3, 1e-4, 10.0, 1e-6)  # conf/config.yaml + trainer_forecast.py's WarmupCosLR(min_lr=1e-6)
