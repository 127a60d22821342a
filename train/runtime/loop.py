"""The training loop shared by every objective (objective.py): epochs over a ShardStream, AdamW, checkpoints, resume.

`run_loop` runs a `Trainer` (trainer.py: restore, open, fit of steps, checkpoint, finish); the pieces it uses are
batches.py (what the loader hands it), skips.py, loop_settings.py (settings, schedule length, seeds) and step.py
(one optimizer step). What they guarantee together:

One item per scenario flows through the loader (a `SkippedScenario` stands in for one that gave nothing to train
on, a `stream.SkippedSample` for a corrupt one `--skip-corrupt` skipped: the loop turns the stream's
`yield_skips` on), and the loader's batch size is the stream's, so every batch is exactly one chunk of the rank's
sample order and the number of scenarios consumed — the stream state a checkpoint stores — is exact even when
scenarios are skipped or DataLoader workers run ahead. Under DDP every rank runs exactly `total_steps` optimizer
steps (an epoch that ends early on one rank rolls into the next epoch), so the collectives inside forward and
backward always pair up; and all ranks agree each step (one small all-reduce) on whether every rank has something
to train on, whether to go on and whether a rank hit a data error, so they skip a batch without pairs together,
stay on the same batch index and stop together.

Exact resume. A checkpoint holds the weights (EMA included), optimizer, scheduler, and EVERY rank's stream
position and sample count (gathered to rank 0; each rank restores its own), plus the skip records so far.
Resumed on another world size, every rank restores the saving ranks' positions together (stream.py: the same
global order goes on, no scenario twice in the epoch) and the run keeps its step schedule (total and warm-up
steps, so the learning-rate schedule goes on unbroken; a step then takes world_size x batch_size scenarios, so
the epochs the run covers by its last step scale with the world size). The
random numbers are not carried as a saved generator state: that was one draw off mid-epoch, because DataLoader
draws a base seed from torch's global generator whenever an iterator is made, and a resumed run makes its
iterator after restoring the state (so the resumed step 3 of a HiVT run, dropout on, differed from the
uninterrupted one). Instead each optimizer step k seeds torch's global generators (CPU and CUDA) from
(seed, rank, k) right before its forward pass (`step_seed`): its dropout masks are a pure function of the run's
seed, the rank and the step, identical in an uninterrupted run and after any number of resumes, whatever drew
random numbers in between (iterators, workers, checkpoint loading). The DataLoader has a generator of its own,
seeded from (seed, epoch), so its worker seeds do not depend on the global one either.

Speed on a GPU (runtime/precision.py for the numerics). The step runs under autocast (`--precision`, bf16 by
default on GPUs that have it) with the losses and normalisation statistics in fp32, and, with `--compile`,
through torch.compile (dynamic shapes: agent and edge counts change every batch). Nothing in the loop reads a
device value back inside a step: the losses stay tensors and are read (`.item()`-like host reads, which wait for
the device) only on the steps that log a metrics row (`--log-every`); the per-step agreement between ranks and
the agent counts the losses need go over the host (distributed.host_group). What remains inside a backbone is
its own: HiVT reads one edge count per radius graph (graph.radius). Batches come in pinned memory on CUDA and
are copied with `non_blocking` (data/loader.py). Each metrics row carries `data_wait_ms`, the mean time per
step the loop waited for its next batch since the previous row, next to `step_ms`, the mean wall time per step:
when they are close, the input pipeline is the bottleneck (bench/pipeline_vs_step.py sizes the workers).

Skips are reported, not hidden: counted by reason (and corrupt samples named: shard, key, reason) in the summary,
as `skipped` / `skipped_corrupt` columns of metrics.csv (running totals over all ranks), and each corrupt sample
as a warning line when the batch that skipped it arrives (the records travel from the workers in the batches).

Each metrics row also holds every loss per source dataset (`tcl/<dataset>`, ...: runtime/per_source.py), summed
on the device between rows and read, pooled over ranks, with the row.
"""

from __future__ import annotations

from typing import Any

from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.runtime.batches import DATA_ERRORS, SkippingCollate, StepBatch
from smartpretrain.train.runtime.launch import Launch
from smartpretrain.train.runtime.loop_settings import LoopSettings, schedule_length, step_seed
from smartpretrain.train.runtime.metrics_sink import MetricsSink
from smartpretrain.train.runtime.objective import Objective
from smartpretrain.train.runtime.observer import StepObserver
from smartpretrain.train.runtime.run_folder import RunFolder
from smartpretrain.train.runtime.step import logged_scalars, train_step
from smartpretrain.train.runtime.trainer import Trainer, TrainingError

# What callers have always imported from here.
__all__ = ["DATA_ERRORS", "LoopSettings", "SkippingCollate", "StepBatch", "Trainer", "TrainingError", "logged_scalars",
           "run_loop", "schedule_length", "step_seed", "train_step"]


def run_loop(objective: Objective, stream: ShardStream, settings: LoopSettings, run: RunFolder, layout: Launch, *,
             config: dict[str, Any], resume: Any = None, stop_after_steps: int | None = None, progress: bool = True,
             checkpoint_extra: dict[str, Any] | None = None, tensorboard: bool | None = None,
             sink: MetricsSink | None = None, observer: StepObserver | None = None) -> dict[str, Any]:
    """Train `objective.module` on `objective.items(stream)`; returns the run summary (also summary.json).

    `resume`: a run folder or checkpoint; a folder without any checkpoint starts again from step 0. Without
    `resume`, a folder whose run has checkpoints is refused; one whose run stopped before its first checkpoint is
    started again in place. `stop_after_steps`: leave after this many steps of this invocation with a checkpoint,
    schedules unchanged (time-boxed jobs; a resume continues). Scalars go through `sink` (default: the run
    folder's metrics.csv, plus TensorBoard event files per `tensorboard`: metrics_sink.py). `observer`: scalars
    measured on the main process at step 0 of a fresh run, every `observer.every` steps and at the end, into the
    same sink (the probes: runtime/observer.py).
    """
    trainer = Trainer(objective, stream, settings, run, layout, config=config, checkpoint_extra=checkpoint_extra)
    trainer.restore(resume)
    trainer.open(progress=progress, tensorboard=tensorboard, sink=sink, observer=observer)
    return trainer.fit(stop_after_steps)
