"""SmartPretrain as an objective of the training loop: window pairs in, TCL + TRL out, the momentum branch after.

Items are the stream's scenarios as window pairs (train/data/pairs.py: each pair a pure function of seed, epoch
and scenario); a batch is both windows featurized by the backbone itself (train/data/pair_batch.py), skipped when
no training agent is left in it; after each optimizer step the momentum branch follows the online one (EMA).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import torch
from smartpretrain.train.backbones.base import Backbone
from smartpretrain.train.data.pair_batch import PairBatch, collate_pair_batch
from smartpretrain.train.data.pairs import WindowPairs
from smartpretrain.train.data.sources import run_sources
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.data.views import WindowPair
from smartpretrain.train.runtime.objective import Objective
from smartpretrain.train.ssl.wrapper import SmartPretrain
from torch import nn


def collate_trainable_pairs(backbone: Backbone, pairs: Sequence[WindowPair],
                            sources: Sequence[str] | None = None) -> PairBatch | None:
    """The pairs' batch (`sources`: the run's dataset table, data/sources.py), or None when the backbone left no
    training agent in it (nothing to contrast)."""
    batch = collate_pair_batch(backbone, pairs, sources)
    return None if batch.num_agents == 0 else batch


class SmartPretrainObjective(Objective):
    """TCL + TRL on window pairs of `history_steps`-step windows (`sampling` and `ordered` as WindowPairs')."""

    def __init__(self, model: SmartPretrain, *, seed: int, ordered: bool = True, sampling: str = "uniform") -> None:
        self.module = model
        self.seed, self.ordered, self.sampling = seed, ordered, sampling
        self.sources: tuple[str, ...] | None = None  # the run's dataset table, known once `items` saw the stream

    def items(self, stream: ShardStream) -> WindowPairs:
        self.sources = run_sources(stream)
        return WindowPairs(stream, self.module.backbone.history_steps, seed=self.seed, ordered=self.ordered,
                           sampling=self.sampling, yield_skips=True)

    def collate_fn(self) -> Callable[[list[Any]], PairBatch | None]:
        if self.sources is None:  # the codes must index the table the loop logs by (runtime/per_source.py)
            raise RuntimeError("collate_fn() needs the run's dataset table: call items(stream) first")
        return functools.partial(collate_trainable_pairs, self.module.backbone, sources=self.sources)

    def move(self, batch: PairBatch, device: torch.device) -> PairBatch:
        return batch.to(device, self.module.backbone)

    def losses(self, model: nn.Module, batch: PairBatch) -> dict[str, torch.Tensor]:
        return model(batch)

    def after_step(self, step: int, total_steps: int) -> dict[str, float]:
        return {"momentum": round(self.module.update_momentum(step, total_steps), 8)}
