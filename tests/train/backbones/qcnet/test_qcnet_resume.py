"""QCNet's pre-training runs: one stopped mid-run and resumed gives the same losses and weights as an uninterrupted
one (dropout on). The command-line flow (pre-train → export-encoder → finetune → eval) is the contract's
(../test_backbone_contract.py)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.runtime.run_folder import load_checkpoint
from smartpretrain.train.tasks.configs import PretrainConfig
from smartpretrain.train.tasks.pretrain import pretrain

# qcnet32 with smaller radii and fewer Fourier bands: a few tenths of a second per step on these scenes.
FAST = {"num_freq_bands": 4, "pl2pl_radius": 20.0, "pl2a_radius": 15.0, "a2a_radius": 15.0, "pl2m_radius": 20.0,
        "a2m_radius": 20.0}


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> str:
    """4 generated AV2 scenarios in shards of 2."""
    root = tmp_path_factory.mktemp("qcnet-runs")
    write_sample(root / "raw" / "train", 4, seed=31, split="train", progress=False)
    convert_split(discover(root / "raw" / "train")["train"], root / "shards", "train",
                  ConvertConfig("argoverse2", shard_size=2), progress=False)
    return str(root / "shards")


def losses(run: Path) -> list[tuple[int, float]]:
    with (run / "metrics.csv").open() as f:
        return [(int(r["step"]), float(r["loss"])) for r in csv.DictReader(f)]


def test_resume_mid_run_gives_the_same_losses(shards: str, tmp_path: Path) -> None:
    def config(out: Path) -> PretrainConfig:
        return PretrainConfig(shards=[shards], out=str(out), model="qcnet32",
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
