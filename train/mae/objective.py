"""Forecast-MAE's MAE as an objective of the training loop (train/runtime/objective.py).

Items: whole scenarios, history AND future, exactly as fine-tuning reads them (train/data/downstream.py): each
scenario of the pre-training shards at its own current step (AV2 49, AV1 19, WOMD 10), the backbone's H history
steps before it and F future steps after it (F from the data when the run starts: tasks/pretrain.py), not the
window pairs of SmartPretrain. A scenario without future steps (a test split) or without any agent observed in
its history is marked skipped and counted, not dropped. The masking happens on the device in `losses`, from
torch's generator that the loop seeds per step: same tokens hidden after a resume, same steps under DDP.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.base import Backbone
from smartpretrain.train.data.downstream import DownstreamSamples
from smartpretrain.train.data.pairs import SkippedScenario
from smartpretrain.train.data.sources import run_sources, source_codes
from smartpretrain.train.data.stream import ShardStream, SkippedSample
from smartpretrain.train.mae.model import MaskedAutoencoder
from smartpretrain.train.runtime.objective import Objective
from torch import nn


class WholeScenarios(DownstreamSamples):
    """Downstream samples, with a scenario that has no agent observed in its history marked skipped too."""

    def __iter__(self) -> Iterator[Scenario | SkippedScenario | SkippedSample]:
        for item in super().__iter__():
            if isinstance(item, Scenario) and not item.valid[:, :item.current_step + 1].any():
                yield SkippedScenario(item.scenario_id, "no agent observed in the history")
            else:
                yield item


@dataclass
class SourcedScenes:
    """The backbone's batch of scenes, with each scene's source dataset as a code into `sources` (data/sources.py)."""

    scenes: Any
    source: torch.Tensor  # [num scenes] int64
    sources: tuple[str, ...]


def collate_scenes(backbone: Backbone, scenarios: Sequence[Scenario],
                   sources: Sequence[str] | None = None) -> SourcedScenes:
    """Scenarios → the backbone's batch (featurized in the loader workers) and their sources (`sources`: the run's
    table; None: these scenarios' datasets in order of appearance)."""
    datasets = [s.dataset for s in scenarios]
    table = tuple(dict.fromkeys(datasets)) if sources is None else tuple(sources)
    return SourcedScenes(backbone.collate([backbone.featurize(s) for s in scenarios]),
                         source_codes(datasets, table), table)


class MAEObjective(Objective):
    """Masked reconstruction of agent histories, futures and lanes over whole scenarios."""

    def __init__(self, model: MaskedAutoencoder) -> None:
        self.module = model
        self.sources: tuple[str, ...] | None = None  # the run's dataset table, known once `items` saw the stream

    def items(self, stream: ShardStream) -> WholeScenarios:
        self.sources = run_sources(stream)
        return WholeScenarios(stream)

    def collate_fn(self) -> Callable[[list[Any]], Any | None]:
        if self.sources is None:  # the codes must index the table the loop logs by (runtime/per_source.py)
            raise RuntimeError("collate_fn() needs the run's dataset table: call items(stream) first")
        return functools.partial(collate_scenes, self.module.backbone, sources=self.sources)

    def move(self, batch: SourcedScenes, device: torch.device) -> SourcedScenes:
        return SourcedScenes(self.module.backbone.to_device(batch.scenes, device),
                             batch.source.to(device, non_blocking=True), batch.sources)

    def losses(self, model: nn.Module, batch: SourcedScenes) -> dict[str, torch.Tensor]:
        return model(batch.scenes, scene_source=batch.source, num_sources=len(batch.sources))
