"""Pre-training: shards → window pairs → SmartPretrain(backbone) with TCL + TRL, in the shared loop (loop.py)."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from .backbones import Backbone, build
from .launch import finished, launch, shutdown
from .loop import SkippingCollate, run_loop
from .pair_batch import PairBatch, collate_pair_batch
from .pairs import WindowPairs
from .run_config import RunConfig
from .run_folder import RunFolder
from .ssl import SmartPretrain
from .stream import ShardStream


@dataclass
class PretrainConfig(RunConfig):
    """Every option of a pre-training run (the shared ones in RunConfig)."""

    command: ClassVar[str] = "pretrain"

    out: str = "runs/pretrain"
    epochs: int = 128  # the paper's
    weights: list[float] | None = None
    tau: float = 0.07
    lam: float = 1.0
    tcl: bool = True
    trl: bool = True
    recon_loss: str = "l1"
    base_momentum: float = 0.996
    ordered: bool = True

    def backbone(self) -> Backbone:
        options = dict(self.model_options)
        if self.history_steps is not None:
            options["history_steps"] = self.history_steps
        return build(self.model, **options)

    def wrapper(self, backbone: Backbone) -> SmartPretrain:
        return SmartPretrain(backbone, tau=self.tau, lam=self.lam, use_tcl=self.tcl, use_trl=self.trl,
                             recon_loss=self.recon_loss, base_momentum=self.base_momentum)  # type: ignore[arg-type]


class PretrainObjective:
    """SmartPretrain's losses; after each step the momentum branch follows the online one (EMA)."""

    def __init__(self, model: SmartPretrain) -> None:
        self.module = model

    def move(self, batch: PairBatch, device: torch.device) -> PairBatch:
        return batch.to(device, self.module.backbone)

    def losses(self, model: nn.Module, batch: PairBatch) -> dict[str, torch.Tensor]:
        return model(batch)

    def after_step(self, step: int, total_steps: int) -> dict[str, float]:
        return {"momentum": round(self.module.update_momentum(step, total_steps), 8)}


def _has_no_agents(batch: PairBatch) -> bool:
    return batch.num_agents == 0


def pretrain(config: PretrainConfig, *, resume: str | Path | None = None, stop_after_steps: int | None = None,
             progress: bool = True) -> dict[str, Any]:
    """Run (or continue, with `resume` = a run folder or checkpoint) pre-training; returns the run summary.

    `stop_after_steps`: leave after this many steps of this invocation, with a checkpoint, without changing the
    schedules (for time-boxed jobs; `--resume` continues where it stopped).
    """
    layout = launch(config.device)
    try:
        torch.manual_seed(config.seed)
        backbone = config.backbone()
        stream = ShardStream(config.shards, weights=config.weights, seed=config.seed,
                             shuffle_buffer=config.shuffle_buffer, skip_corrupt=config.skip_corrupt,
                             batch_size=config.batch_size)
        pairs = WindowPairs(stream, backbone.history_steps, seed=config.seed, ordered=config.ordered,
                            yield_skips=True)
        collate = SkippingCollate(functools.partial(collate_pair_batch, backbone), _has_no_agents)
        stored = {**dataclasses.asdict(config), "history_steps": backbone.history_steps}
        summary = run_loop(PretrainObjective(config.wrapper(backbone)), stream, pairs, collate, config.settings(),
                           RunFolder(config.out), layout, config=stored, resume=resume,
                           stop_after_steps=stop_after_steps, progress=progress,
                           checkpoint_extra={"model_name": config.model, "history_steps": backbone.history_steps})
        finished(layout)
        return summary
    finally:
        shutdown(layout)
