"""HPNet's pre-training runs: an interrupted run resumes to the same losses and weights as an uninterrupted one
(dropout on). The command-line flow (pre-train with one mode token → export → fine-tune with six, tiled → eval) is
the contract's (../test_backbone_contract.py)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from smartpretrain.train.runtime.run_folder import load_checkpoint
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain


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
