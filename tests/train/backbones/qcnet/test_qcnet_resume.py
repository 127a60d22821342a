"""QCNet through the CLI: pre-train → export-encoder → finetune → eval with `--model qcnet32` on tiny generated AV2
shards, for both SSL embeddings; and a pre-training run stopped mid-run and resumed gives the same losses and
weights as an uninterrupted one (dropout on)."""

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
from smartpretrain.train.tasks.configs import PretrainConfig
from smartpretrain.train.tasks.export import read_encoder
from smartpretrain.train.tasks.pretrain import pretrain
from typer.testing import CliRunner

# qcnet32 with smaller radii and fewer Fourier bands: a few tenths of a second per step on these scenes.
FAST = {"num_freq_bands": 4, "pl2pl_radius": 20.0, "pl2a_radius": 15.0, "a2a_radius": 15.0, "pl2m_radius": 20.0,
        "a2m_radius": 20.0}


def options(extra: dict | None = None) -> list[str]:
    out = []
    for key, value in {**FAST, **(extra or {})}.items():
        out += ["--model-option", f"{key}={json.dumps(value) if not isinstance(value, str) else value}"]
    return out


@pytest.fixture(scope="module")
def shard_sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("qcnet-cli")
    out = {}
    for split, n, seed in (("train", 4, 31), ("val", 2, 901)):
        write_sample(root / "raw" / split, n, seed=seed, split=split, progress=False)
        items = discover(root / "raw" / split)[split]
        convert_split(items, root / "shards" / split, split, ConvertConfig("argoverse2", shard_size=2),
                      progress=False)
        out[split] = str(root / "shards" / split)
    return out


def losses(run: Path) -> list[tuple[int, float]]:
    with (run / "metrics.csv").open() as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


@pytest.mark.parametrize("ssl_embedding", ["decoder", "agent"])
def test_pretrain_export_finetune_eval(shard_sets: dict[str, str], tmp_path: Path, ssl_embedding: str) -> None:
    runner = CliRunner(env={"COLUMNS": "400"})
    common = ["--batch-size", "2", "--workers", "0", "--device", "cpu", "--no-progress"]
    pre = tmp_path / "pre"
    result = runner.invoke(app, ["pretrain", "--model", "qcnet32", "--shards", shard_sets["train"], "--out", str(pre),
                                 "--max-steps", "2", *options({"ssl_embedding": ssl_embedding}), *common])
    assert result.exit_code == 0, result.output
    stored = json.loads((pre / "config.json").read_text())
    assert stored["model"] == "qcnet32" and stored["epochs"] == 32 and stored["lr"] == 1.5e-3  # the QCNet recipe
    assert stored["warmup_start_lr"] == 1e-4 and stored["final_weight_decay"] == 0.1
    assert stored["model_options"]["ssl_embedding"] == ssl_embedding
    checkpoint = load_checkpoint(pre)["model"]
    has_ssl_decoder = any(k.startswith("backbone.ssl_decoder.") for k in checkpoint)
    assert has_ssl_decoder == (ssl_embedding == "decoder")

    encoder = tmp_path / "encoder.pt"
    result = runner.invoke(app, ["export-encoder", str(pre), "--out", str(encoder)])
    assert result.exit_code == 0, result.output
    payload = read_encoder(encoder)
    assert payload["history_steps"] == 20
    assert payload["state_dict"] and all(k.startswith(("map_encoder.", "agent_encoder."))
                                         for k in payload["state_dict"])
    # SSL trained the encoder: the exported weights are the pre-trained ones, not a fresh initialisation
    branch = payload["branch"]
    for key, value in payload["state_dict"].items():
        prefix = "backbone." if branch == "online" else "momentum_backbone."
        assert torch.equal(value, checkpoint[prefix + key]), key

    tuned = tmp_path / "ft"
    result = runner.invoke(app, ["finetune", "--shards", shard_sets["train"], "--out", str(tuned), "--init",
                                 str(encoder), "--max-steps", "2", "--lr", "0", *common])
    assert result.exit_code == 0, result.output
    report = json.loads((tuned / "config.json").read_text())["init_report"]
    assert report["unexpected"] == [] and report["loaded"]
    assert all(k.startswith(("decoder.", "ssl_decoder.")) for k in report["missing"])
    stored = json.loads((tuned / "config.json").read_text())
    assert stored["future_steps"] == 60 and stored["history_steps"] == 20 and stored["weight_decay"] == 1e-4
    weights = load_checkpoint(tuned)["model"]
    for key, value in payload["state_dict"].items():  # lr 0: the encoder is still the pre-trained one
        assert torch.equal(weights[key], value), key

    out = tmp_path / "eval.json"
    result = runner.invoke(app, ["eval", str(tuned), "--shards", shard_sets["val"], "--out", str(out),
                                 "--no-progress", "--batch-size", "2"])
    assert result.exit_code == 0, result.output
    metrics = json.loads(out.read_text())[str(tuned)][shard_sets["val"]]
    assert metrics["agents"] == 2 and metrics["minFDE@6"] > 0 and metrics["minADE@6"] <= metrics["minFDE@6"] * 2


def test_resume_mid_run_gives_the_same_losses(shard_sets: dict[str, str], tmp_path: Path) -> None:
    def config(out: Path) -> PretrainConfig:
        return PretrainConfig(shards=[shard_sets["train"]], out=str(out), model="qcnet32",
                              model_options={**FAST, "dropout": 0.3}, epochs=1, batch_size=2, lr=1e-3, workers=0,
                              checkpoint_every=100, log_every=1, device="cpu", seed=3, shuffle_buffer=4)

    straight = tmp_path / "straight"
    pretrain(config(straight), progress=False)
    split = tmp_path / "split"
    pretrain(config(split), stop_after_steps=1, progress=False)
    state = load_checkpoint(split)
    assert state["step"] == 1 and state["stream"]["epoch"] == 0 and state["stream"]["consumed"] == 2  # mid-epoch
    summary = pretrain(config(split), resume=split, progress=False)
    assert summary["steps"] == summary["total_steps"] == 2
    expected = losses(straight)
    assert [s for s, _ in expected] == [1, 2]
    assert losses(split) == [(s, pytest.approx(v, rel=1e-6, abs=1e-6)) for s, v in expected]
    left, right = load_checkpoint(straight)["model"], load_checkpoint(split)["model"]
    assert left.keys() == right.keys()
    for name in left:
        torch.testing.assert_close(left[name], right[name], rtol=0, atol=1e-6, msg=name)
