"""Fine-tuning (or training from scratch): downstream samples → the backbone's own supervised loss and schedule.

A downstream sample is a whole converted scenario with the dataset's own split into history and future (AV1
20/30, AV2 50/60, WOMD 11/80): the backbone reads `history_steps` steps ending at the scenario's current step and
predicts `future_steps` after it. The future length comes from the data (the first scenario of the shards), the
history length from the pre-trained encoder when there is one (its temporal layers were built for it), else from
the model preset. With `--init` the encoder starts from exported pre-trained weights (missing and unexpected keys
are reported; a shape mismatch is an error); the decoder always starts fresh.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones import Backbone, build
from smartpretrain.train.data.downstream import DownstreamSamples
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.runtime.launch import finished, launch, shutdown
from smartpretrain.train.runtime.loop import run_loop
from smartpretrain.train.runtime.objective import Objective
from smartpretrain.train.runtime.precision import autocast_off
from smartpretrain.train.runtime.run_folder import RunFolder
from smartpretrain.train.tasks.configs import FinetuneConfig
from smartpretrain.train.tasks.encoder_file import load_encoder, read_encoder
from smartpretrain.train.tasks.horizons import resolve_horizons
from torch import nn


def build_backbone(model: str, history_steps: int | None, future_steps: int, options: dict[str, Any]) -> Backbone:
    kwargs = dict(options)
    if history_steps is not None:
        kwargs["history_steps"] = history_steps
    kwargs["future_steps"] = future_steps
    return build(model, **kwargs)


def collate_labelled(backbone: Backbone, scenarios: Sequence[Scenario]) -> Any | None:
    """Scenarios → the backbone's batch (featurized in the loader workers), or None when no agent of it has a
    label the backbone trains on."""
    batch = backbone.collate([backbone.featurize(s) for s in scenarios])
    return batch if bool(backbone.has_labels(batch).any()) else None


class FinetuneObjective(Objective):
    """The backbone's own supervised loss on its own prediction, over downstream samples."""

    def __init__(self, backbone: Backbone) -> None:
        self.module = backbone

    def items(self, stream: ShardStream) -> DownstreamSamples:
        return DownstreamSamples(stream)

    def collate_fn(self) -> Callable[[list[Any]], Any | None]:
        return functools.partial(collate_labelled, self.module)

    def move(self, batch: Any, device: torch.device) -> Any:
        return self.module.to_device(batch, device)

    def losses(self, model: nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """The backbone's loss in float32 with autocast off, on its prediction made under the run's precision."""
        prediction = model(batch)
        with autocast_off(prediction.trajectories.device):
            loss = self.module.loss(batch, prediction.full_precision())
        return {"loss": loss, "num_agents": self.module.has_labels(batch).sum()}



def check_init_model(config: FinetuneConfig) -> None:
    """An encoder file fits only the model it was exported from: another --model is refused, naming both (the CLI
    takes the encoder's model when --model is not given)."""
    from smartpretrain.train.runtime.options import OptionError

    encoder = read_encoder(config.init)
    if str(encoder["model"]) != config.model:
        raise OptionError(f"--init {config.init} holds a {encoder['model']} encoder and --model is {config.model}: "
                          f"give --model {encoder['model']} (or leave --model out to take the encoder's)")


def finetune(config: FinetuneConfig, *, resume: str | Path | None = None, stop_after_steps: int | None = None,
             progress: bool = True, tensorboard: bool | None = None) -> dict[str, Any]:
    """Run (or continue) fine-tuning; returns the run summary (with the encoder load report when --init)."""
    config = config.with_recipe()
    if resume is not None:
        config = config.resumed_in(resume)
    elif config.init is not None:
        check_init_model(config)
    layout = launch(config.device)
    try:
        torch.manual_seed(config.seed)
        history, future = resolve_horizons(config)
        backbone = build_backbone(config.model, history, future, config.model_options)
        report = None
        if config.init is not None and resume is None:
            report = load_encoder(backbone, config.init)
            if layout.is_main:
                print(f"init from {config.init} (a {config.model} encoder, H={backbone.history_steps}): "
                      f"{len(report.loaded)} tensors loaded, {len(report.missing)} missing (trained fresh), "
                      f"{len(report.unexpected)} unexpected")
        stream = ShardStream(config.shards, seed=config.seed, shuffle_buffer=config.shuffle_buffer,
                             skip_corrupt=config.skip_corrupt, batch_size=config.batch_size,
                             cache_dir=config.cache_dir, cache_limit=config.cache_limit)
        stored = {**config.stored(), "history_steps": backbone.history_steps,
                  "future_steps": backbone.future_steps}
        if report is not None:
            stored["init_report"] = dataclasses.asdict(report)
        if resume is not None:
            config.check_resume(stored)
        summary = run_loop(FinetuneObjective(backbone), stream, config.settings(), RunFolder(config.out), layout,
                           config=stored, resume=resume, stop_after_steps=stop_after_steps, progress=progress,
                           tensorboard=tensorboard,
                           checkpoint_extra={"model_name": config.model})
        if report is not None:
            summary["init"] = {"loaded": len(report.loaded), "missing": report.missing,
                               "unexpected": report.unexpected}
        finished(layout)
        return summary
    finally:
        shutdown(layout)


def backbone_from_run(run: str | Path) -> Backbone:
    """The fine-tuned backbone of a run folder (its last checkpoint), in eval mode, on the CPU. A folder that is not
    a fine-tuning run, or whose checkpoint holds another model than its config.json names, is a RunFolderError."""
    from smartpretrain.train.runtime.run_folder import RunFolderError, load_checkpoint

    folder = RunFolder(run)
    stored = folder.read_config()
    if stored.get("command") != "finetune":
        raise RunFolderError(f"{run}: a {stored.get('command')!r} run; evaluate a fine-tuning run (`sp-train "
                             f"finetune`, or a folder from `sp-train import-checkpoint`)")
    state = load_checkpoint(run)
    saved = state.get("model_name")
    if saved is not None and saved != stored["model"]:
        raise RunFolderError(f"{run}: its checkpoint (step {state['step']}) holds a {saved} model, its config.json "
                             f"names {stored['model']}: the checkpoint comes from another run")
    backbone = build_backbone(stored["model"], stored["history_steps"], stored["future_steps"],
                              stored.get("model_options", {}))
    try:
        backbone.load_state_dict(state["model"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        reason = " ".join(line.strip() for line in first[:2])[:300]
        raise RunFolderError(f"{run}: its checkpoint (step {state['step']}) does not fit the {stored['model']} model "
                             f"its config.json names: {reason}") from exc
    backbone.eval()
    return backbone
