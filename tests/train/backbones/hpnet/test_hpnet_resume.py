"""HPNet through the command line: pre-train (one mode token) → export the encoder → fine-tune (six modes, tiled
from the pre-trained one) → evaluate, with `--model hpnet32` on tiny generated AV2 shards; and an interrupted
pre-training run that resumes to the same losses and weights as an uninterrupted one (dropout on)."""

from __future__ import annotations

import csv
import json
import math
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


@pytest.fixture(scope="module")
def shard_sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("hpnet-cli")
    out = {}
    for split, n, seed in (("train", 4, 31), ("val", 2, 900)):
        write_sample(root / "raw" / split, n, seed=seed, split=split, progress=False)
        items = discover(root / "raw" / split)[split]
        convert_split(items, root / "shards" / split, split,
                      ConvertConfig("argoverse2", shard_size=2, track_filter="all"), progress=False)
        out[split] = str(root / "shards" / split)
    return out


def invoke(*args: object) -> str:
    result = CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def test_pretrain_export_finetune_eval(shard_sets: dict[str, str], tmp_path: Path) -> None:
    fast = ["--workers", "0", "--device", "cpu", "--no-progress", "--batch-size", "2"]
    invoke("pretrain", "--shards", shard_sets["train"], "--out", tmp_path / "pre", "--model", "hpnet32",
           "--max-steps", "2", "--model-option", "l2a_radius=15", "--model-option", "a2a_radius=15", *fast)
    pre = load_checkpoint(tmp_path / "pre")["model"]
    assert pre["backbone.mode_tokens.weight"].shape == (1, 32)  # the family's pre-training option
    assert pre["momentum_backbone.mode_tokens.weight"].shape == (1, 32)

    encoder = tmp_path / "encoder.pt"
    invoke("export-encoder", tmp_path / "pre", "--out", encoder)
    payload = read_encoder(encoder)
    assert payload["model"] == "hpnet32" and "num_modes" not in payload["model_options"]
    assert payload["state_dict"]["mode_tokens.weight"].shape == (1, 32)
    assert not any(k.startswith(("proposal_head.", "refine_", "prob_head.")) for k in payload["state_dict"])

    output = invoke("finetune", "--init", encoder, "--shards", shard_sets["train"], "--out", tmp_path / "ft",
                    "--max-steps", "1", "--lr", "0", *fast)
    assert "tensors loaded" in output
    report = json.loads((tmp_path / "ft" / "config.json").read_text())["init_report"]
    assert "mode_tokens.weight" in report["loaded"] and report["unexpected"] == []
    assert "refine_head.0.weight" in report["missing"]
    tuned = load_checkpoint(tmp_path / "ft")["model"]
    token = payload["state_dict"]["mode_tokens.weight"][0]
    assert tuned["mode_tokens.weight"].shape == (6, 32)
    for k in range(6):  # lr 0: still the pre-trained token, in every mode
        assert torch.equal(tuned["mode_tokens.weight"][k], token)
    for key in ("map_encoder.lane_attn.q.weight", "proposal_attention.history_layers.0.k.weight"):
        assert torch.equal(tuned[key], payload["state_dict"][key]), key

    metrics = tmp_path / "metrics.json"
    output = invoke("eval", tmp_path / "ft", "--shards", shard_sets["val"], "--out", metrics, "--no-progress",
                    "--batch-size", "2")
    assert "| minADE |" in output
    result = json.loads(metrics.read_text())[str(tmp_path / "ft")][shard_sets["val"]]
    assert result["agents"] == 2  # AV2's benchmark: the focal track of each scenario
    assert all(math.isfinite(result[name]) for name in ("minADE@6", "minFDE@6", "MR@6", "minFDE@1"))


def losses(run: Path) -> list[tuple[int, float]]:
    with (run / "metrics.csv").open() as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


def test_resume_mid_run_gives_the_same_losses(run_shards: Path, tmp_path: Path) -> None:
    def config(out: Path) -> PretrainConfig:
        return PretrainConfig(shards=[str(run_shards)], out=str(out), model="hpnet32", epochs=1, max_steps=3,
                              batch_size=2, lr=1e-3, workers=0, checkpoint_every=100, log_every=1, device="cpu",
                              seed=3, shuffle_buffer=4, model_options={"dropout": 0.3})

    straight = tmp_path / "straight"
    pretrain(config(straight), progress=False)
    split = tmp_path / "split"
    pretrain(config(split), stop_after_steps=1, progress=False)
    assert load_checkpoint(split)["step"] == 1
    summary = pretrain(config(split), resume=split, progress=False)
    assert summary["steps"] == 3
    expected = losses(straight)
    assert [s for s, _ in expected] == [1, 2, 3] and len({v for _, v in expected}) == 3
    assert losses(split) == [(s, pytest.approx(v, rel=1e-6, abs=1e-6)) for s, v in expected]
    a, b = load_checkpoint(straight)["model"], load_checkpoint(split)["model"]
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=1e-6, msg=name)
