"""`step_seed` gives every optimizer step its own random numbers: a backbone's dropout masks differ from one step
to the next, and an interrupted and resumed run still draws exactly the masks (and losses) of an uninterrupted one.
(The resume tests alone would pass with one seed for every step: the masks would then repeat, not differ.)"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import torch
from smartpretrain.train.backbones import register
from smartpretrain.train.runtime.loop import step_seed
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone

MASKS: list[torch.Tensor] = []  # the dropout mask of every training-mode encode, in order


class DropoutTiny(TinyBackbone):
    """The tiny backbone with dropout on its embedding; records the mask of each training-mode encode."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.dropout = torch.nn.Dropout(0.5)

    def encode(self, batch: dict[str, Any]) -> torch.Tensor:
        embedding = super().encode(batch)
        if not self.training:
            return embedding
        mask = self.dropout(torch.ones(embedding.shape[-1])) != 0  # the step's first draw, then the real one
        MASKS.append(mask)
        return self.dropout(embedding)


register("tinydrop", DropoutTiny, {"tinydrop10": {"history_steps": 10, "embed_dim": 16}})


def config(shards: Path, out: Path) -> PretrainConfig:
    return PretrainConfig(shards=[str(shards)], out=str(out), model="tinydrop10", epochs=1, batch_size=2, lr=1e-3,
                          workers=0, checkpoint_every=100, log_every=1, device="cpu", seed=5,
                          objective_options={"ssl_variant": "paper"})


def losses(run: Path) -> list[str]:
    with (run / "metrics.csv").open() as f:
        return [r["loss"] for r in csv.DictReader(f)]


def test_step_seeds_differ_from_step_to_step_and_rank_to_rank() -> None:
    seeds = {step_seed(5, rank, step) for rank in range(4) for step in range(1, 201)}
    assert len(seeds) == 800
    assert step_seed(5, 0, 3) == step_seed(5, 0, 3) != step_seed(6, 0, 3)


def test_dropout_masks_differ_between_steps_while_a_resume_stays_exact(run_shards: Path, tmp_path: Path) -> None:
    MASKS.clear()
    pretrain(config(run_shards, tmp_path / "straight"), progress=False, tensorboard=False)
    straight = list(MASKS)
    assert len(straight) == 5  # 10 scenarios, batch 2: one online encode per step (paper variant: no momentum
    # dropout)
    for before, after in zip(straight, straight[1:]):
        assert not torch.equal(before, after)
    MASKS.clear()
    pretrain(config(run_shards, tmp_path / "split"), stop_after_steps=2, progress=False, tensorboard=False)
    pretrain(config(run_shards, tmp_path / "split"), resume=tmp_path / "split", progress=False, tensorboard=False)
    assert len(MASKS) == 5 and all(torch.equal(a, b) for a, b in zip(MASKS, straight))
    assert losses(tmp_path / "split") == losses(tmp_path / "straight")
