"""Pre-training: shards → the run's objective around the backbone, in the shared loop (runtime/loop.py).

The objective is a registered plug-in (`PretrainConfig.objective`; train/runtime/objectives.py): SmartPretrain by
default (window pairs → TCL + TRL, ssl/), or e.g. the model's own masked autoencoder (`mae`, mae/). An objective
that trains on futures (`needs_future`) gets its backbone's future length from the data (the first scenario of the
shards, as fine-tuning does) unless `--model-option future_steps=...` says otherwise; it is written into the run's
model options, so resume and export rebuild the same model.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.runtime.launch import Launch, finished, launch, shutdown
from smartpretrain.train.runtime.loop import run_loop
from smartpretrain.train.runtime.run_folder import RunFolder
from smartpretrain.train.tasks.configs import PretrainConfig
from smartpretrain.train.tasks.horizons import data_future_steps

if TYPE_CHECKING:
    from smartpretrain.train.backbones import Backbone
    from smartpretrain.train.probe.observer import ProbeObserver


def with_data_future(config: PretrainConfig) -> PretrainConfig:
    """A config whose model options name the data's future length when its objective trains on futures (unchanged
    otherwise, or when the options already name one)."""
    if not config.plugin().needs_future or "future_steps" in config.model_options:
        return config
    fix = f"--objective {config.objective} reconstructs futures; pre-train it on a split with them"
    future = data_future_steps(config.shards, config.skip_corrupt, fix)
    return dataclasses.replace(config, model_options={**config.model_options, "future_steps": future})


def probe_observer(config: PretrainConfig, backbone: Backbone, layout: Launch) -> ProbeObserver | None:
    """The run's representation probes (`--probe-every`), on the main process only; None when off."""
    if not config.probe_every or not layout.is_main:
        return None
    if not config.probe_shards:
        raise ValueError("--probe-every needs --probe-shards (held-out shards, not the training ones)")
    from smartpretrain.train.probe.heldout import HeldOutSet
    from smartpretrain.train.probe.observer import ProbeObserver

    heldout = HeldOutSet.load(config.probe_shards, backbone.history_steps, limit=config.probe_scenarios,
                              skip_corrupt=config.skip_corrupt)
    return ProbeObserver(backbone, heldout, config.probe_every, layout.device, config.probe_batch_size)


def pretrain(config: PretrainConfig, *, resume: str | Path | None = None, stop_after_steps: int | None = None,
             progress: bool = True, tensorboard: bool | None = None) -> dict[str, Any]:
    """Run (or continue, with `resume` = a run folder or checkpoint) pre-training; returns the run summary. A
    resume writes into the folder of `resume` and refuses options other than the run's (but the resumable ones).

    `stop_after_steps`: leave after this many steps of this invocation, with a checkpoint, without changing the
    schedules (for time-boxed jobs; `--resume` continues where it stopped).
    """
    config = with_data_future(config.with_recipe().with_objective())
    if resume is not None:
        config = config.resumed_in(resume)
    layout = launch(config.device)
    try:
        torch.manual_seed(config.seed)
        backbone = config.backbone()
        model = config.trained_module(backbone)
        stream = ShardStream(config.shards, weights=config.weights, seed=config.seed,
                             shuffle_buffer=config.shuffle_buffer, skip_corrupt=config.skip_corrupt,
                             batch_size=config.batch_size,
                             cache_dir=config.cache_dir, cache_limit=config.cache_limit)
        stored = {**config.stored(), "history_steps": backbone.history_steps}
        if resume is not None:
            config.check_resume(stored)
        summary = run_loop(config.plug_in(model), stream, config.settings(), RunFolder(config.out), layout,
                           config=stored, resume=resume, stop_after_steps=stop_after_steps, progress=progress,
                           tensorboard=tensorboard, observer=probe_observer(config, backbone, layout),
                           checkpoint_extra={"model_name": config.model, "history_steps": backbone.history_steps})
        finished(layout)
        return summary
    finally:
        shutdown(layout)
