"""The training loop shared by every objective (objective.py): epochs over a ShardStream, AdamW, checkpoints, resume.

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
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from smartpretrain.schema.codec import DecodeError
from smartpretrain.schema.manifest import ManifestError
from smartpretrain.schema.progress import progress_bar
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.schema.storage import RemoteError
from smartpretrain.schema.versioning import SchemaVersionError
from smartpretrain.train.data.loader import BatchLoader, loader_settings
from smartpretrain.train.data.pairs import SkippedScenario
from smartpretrain.train.data.stream import ShardStream, SkippedSample
from smartpretrain.train.runtime.launch import Launch, all_true, gather_objects, mean_over_ranks
from smartpretrain.train.runtime.metrics_sink import MetricsSink, run_sink
from smartpretrain.train.runtime.objective import Objective
from smartpretrain.train.runtime.observer import StepObserver
from smartpretrain.train.runtime.optim import build_optimizer
from smartpretrain.train.runtime.precision import Precision, enable_tf32, resolve_precision
from smartpretrain.train.runtime.run_folder import RunFolder, RunFolderError, load_checkpoint
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import IterableDataset
from tqdm import tqdm

# Errors of the data (not of the code) that a DataLoader worker hands to the trainer as they are (see _CarryErrors)
DATA_ERRORS = (ShardError, ManifestError, SchemaVersionError, DecodeError, RemoteError)
CORRUPT_SAMPLE, CORRUPT_SHARD = "corrupt sample", "corrupt shard"
MAX_NAMED_SKIPS = 1000  # corrupt samples named in summary.json (all are counted)


class TrainingError(RuntimeError):
    """A run that cannot go on for a reason of its data or setup (the message says which); no traceback needed."""


@dataclass
class StepBatch:
    """One loader batch: the collated training items (None if there were none) and the stream bookkeeping."""

    batch: Any
    consumed: int  # scenarios of the stream this batch used up (trained on or skipped)
    skipped: dict[str, int]
    corrupt: list[tuple[str, str | None, str]] = field(default_factory=list)  # (shard, key or None, reason)
    error: BaseException | None = None  # a data error raised where this batch was made (re-raised by the loop)


@dataclass(frozen=True)
class _Failure:
    """Stands in the item stream for a data error raised while iterating (see `_CarryErrors`)."""

    error: BaseException


class _CarryErrors(IterableDataset):
    """Iterates `items`; a data error (DATA_ERRORS) becomes a last `_Failure` item, so the trainer re-raises the
    original error with its own message — DataLoader re-raises a worker's error as a copy whose message is the
    worker's whole traceback."""

    def __init__(self, items: Iterable[Any]) -> None:
        self.items = items

    def __iter__(self) -> Iterator[Any]:
        try:
            yield from self.items
        except DATA_ERRORS as exc:
            yield _Failure(exc)


class SkippingCollate:
    """Loader collate: drop the skip markers (counting them by reason, naming corrupt samples), collate the rest
    with `collate` (the objective's; None: nothing to train on)."""

    def __init__(self, collate: Callable[[list], Any | None]) -> None:
        self.collate = collate

    def __call__(self, items: Sequence[Any]) -> StepBatch:
        failure = next((item for item in items if isinstance(item, _Failure)), None)
        markers = (SkippedScenario, SkippedSample, _Failure)
        kept = [item for item in items if not isinstance(item, markers)]
        skipped: Counter = Counter()
        corrupt = []
        for item in items:
            if isinstance(item, SkippedScenario):
                skipped[item.reason] += 1
            elif isinstance(item, SkippedSample):
                skipped[CORRUPT_SHARD if item.key is None else CORRUPT_SAMPLE] += 1
                corrupt.append((item.shard, item.key, item.reason))
        if failure is not None:
            return StepBatch(None, len(items), dict(skipped), corrupt, failure.error)
        batch = self.collate(kept) if kept else None
        return StepBatch(batch, len(items), dict(skipped), corrupt)


@dataclass
class LoopSettings:
    epochs: int
    max_steps: int | None
    batch_size: int
    lr: float
    weight_decay: float
    warmup_steps: int | None  # None: `warmup_epochs` of steps, or 5% of the run when that is None too
    warmup_epochs: float | None
    warmup_start_lr: float
    final_lr: float
    final_weight_decay: float | None
    workers: int
    checkpoint_every: int
    log_every: int
    seed: int
    name: str  # progress bar label and the config's "command"
    precision: str = "auto"  # runtime/precision.py: auto, fp32, bf16, fp16
    compile: bool = False  # torch.compile the trained module
    grad_clip_norm: float | None = None  # the recipe's gradient clipping (None: none)

    @classmethod
    def of(cls, config: Any, name: str) -> LoopSettings:
        """The loop's settings from a run config that has fields of the same names (pretrain, finetune)."""
        names = [f.name for f in dataclasses.fields(cls) if f.name != "name" and hasattr(config, f.name)]
        return cls(**{n: getattr(config, n) for n in names}, name=name)


def step_seed(seed: int, rank: int, step: int) -> int:
    """The seed of torch's global generators for optimizer step `step` on `rank` (module docstring: exact resume)."""
    return int(np.random.SeedSequence([int(seed), int(rank), int(step)]).generate_state(1, np.uint64)[0] >> 1)


def _loader_seed(seed: int, epoch: int) -> int:
    """The DataLoader generator's seed for an epoch (its workers' seeds follow from it)."""
    return int(np.random.SeedSequence([int(seed), int(epoch), 0x10AD]).generate_state(1, np.uint64)[0] >> 1)


def schedule_length(stream: ShardStream, settings: LoopSettings) -> tuple[int, int, int]:
    """(steps per epoch, total steps, warm-up steps) of a run."""
    per_epoch = max(1, math.ceil(len(stream) / settings.batch_size))
    total = per_epoch * settings.epochs
    if settings.max_steps is not None:
        total = min(total, settings.max_steps)
    if settings.warmup_steps is not None:
        warmup = settings.warmup_steps
    elif settings.warmup_epochs is not None:
        warmup = min(total, round(settings.warmup_epochs * per_epoch))
    else:
        warmup = max(1, total // 20)
    return per_epoch, total, warmup


class _Skips:
    """This rank's skip records (rank 0 also holds those restored from a checkpoint, so sums over ranks are
    global), and the warning line for each corrupt sample as it is seen."""

    def __init__(self, layout: Launch, bar: tqdm) -> None:
        self.layout, self.bar = layout, bar
        self.counts: Counter = Counter()
        self.corrupt: list[tuple[str, str | None, str]] = []
        self.corrupt_total = 0
        self._warned_shards: set[str] = set()

    def restore(self, state: dict[str, Any]) -> None:
        self.counts.update({str(k): int(v) for k, v in state.get("skipped", {}).items()})
        self.corrupt = [(str(s), None if k is None else str(k), str(r)) for s, k, r in state.get("skipped_samples", [])]
        self.corrupt_total = int(state.get("skipped_corrupt", len(self.corrupt)))

    def add(self, item: StepBatch) -> None:
        self.counts.update(item.skipped)
        for shard, key, reason in item.corrupt:
            self.corrupt_total += 1
            if len(self.corrupt) < MAX_NAMED_SKIPS:
                self.corrupt.append((shard, key, reason))
            if key is None and shard in self._warned_shards:
                continue
            self._warned_shards.add(shard)
            where = f"rank {self.layout.rank}: " if self.layout.distributed else ""
            what = f"{shard}: sample {key}" if key is not None else f"every sample of {shard} this rank reads"
            self.bar.write(f"warning: {where}--skip-corrupt skipped {what}: {reason}", file=sys.stderr)

    def merged(self) -> dict[str, Any]:
        """Every rank's records together (a collective: all ranks call it at the same point)."""
        parts = gather_objects((dict(self.counts), self.corrupt, self.corrupt_total), self.layout)
        counts: Counter = Counter()
        corrupt: list[tuple[str, str | None, str]] = []
        for part_counts, part_corrupt, _ in parts:
            counts.update(part_counts)
            corrupt.extend(part_corrupt)
        return {"skipped": dict(counts), "skipped_corrupt": sum(p[2] for p in parts),
                "skipped_samples": [list(c) for c in corrupt[:MAX_NAMED_SKIPS]]}


def train_step(objective: Objective, trained: nn.Module, batch: Any, device: torch.device, precision: Precision,
               optimizer: torch.optim.Optimizer, grad_clip_norm: float | None = None) -> dict[str, torch.Tensor]:
    """One optimizer step on a batch: move, forward and losses under autocast, backward, gradient clipping when the
    recipe asks for it, optimizer step (through the fp16 gradient scaler). Returns the losses as tensors: no host
    read here (module docstring)."""
    moved = objective.move(batch, device)
    with precision.autocast():
        losses = objective.losses(trained, moved)
    optimizer.zero_grad(set_to_none=True)
    precision.backward(losses["loss"])
    if grad_clip_norm is not None:
        precision.clip_grad_norm(optimizer, grad_clip_norm)
    precision.step(optimizer)
    return losses


def logged_scalars(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    """The scalar losses as floats: the host reads of a logging step (they wait for the device)."""
    return {name: float(value.detach()) for name, value in losses.items() if value.ndim == 0}


@dataclass
class _Timing:
    """Wall time and data-wait time since the last metrics row, for its `step_ms` and `data_wait_ms`."""

    started: float = field(default_factory=time.perf_counter)
    waited: float = 0.0
    steps: int = 0

    def row(self) -> dict[str, float]:
        steps = max(1, self.steps)
        return {"step_ms": round(1000.0 * (time.perf_counter() - self.started) / steps, 3),
                "data_wait_ms": round(1000.0 * self.waited / steps, 3)}


def _resume_point(resume: Any, say: Callable[[str], None]) -> Any:
    """The checkpoint to resume from, or None to start the run again from step 0: a run folder that holds no
    checkpoint at all stopped before its first one (e.g. on a corrupt shard), so there is nothing to lose."""
    target = Path(resume)
    folder = RunFolder(target if target.is_dir() else target.parent.parent)
    if (target.is_dir() or target.name == "last.pt") and not folder.has_checkpoint():
        say(f"{folder.path} has no checkpoint (the run stopped before its first one): starting it again from "
            f"step 0 with its stored config")
        return None
    return resume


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
    def say(message: str) -> None:
        if layout.is_main:
            print(message, file=sys.stderr, flush=True)

    def warn(message: str) -> None:
        say(f"warning: {message}")

    model = objective.module
    model.to(layout.device)
    precision = Precision(resolve_precision(settings.precision, layout.device), layout.device)
    enable_tf32(layout.device)
    stream.yield_skips = True  # one item per stream position (module docstring)
    items = objective.items(stream)
    restart = resume is not None and _resume_point(resume, say) is None
    if restart:
        resume = None
    state = load_checkpoint(resume, warn=warn) if resume is not None else None
    ranks = None if state is None else state.get("ranks")
    elastic = ranks is not None and len(ranks) != layout.world_size
    per_epoch, total_steps, warmup = schedule_length(stream, settings)
    if elastic:  # the run's step schedule, kept (module docstring)
        planned = state.get("schedule") or run.read_config()
        total_steps, warmup = int(planned["total_steps"]), int(planned["warmup_steps"])
    optimizer, scheduler, decay = build_optimizer(
        [model], lr=settings.lr, weight_decay=settings.weight_decay, total_steps=total_steps, warmup_steps=warmup,
        warmup_start_lr=settings.warmup_start_lr, final_lr=settings.final_lr,
        final_weight_decay=settings.final_weight_decay, fused=layout.device.type == "cuda")
    step, epoch, samples_before = 0, 0, 0
    restored: dict[str, Any] = {}
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        precision.load_state_dict(state.get("grad_scaler", {}))
        if elastic:  # every saving rank's position together; the per-rank count restarts from their mean
            stream.load_state_dict([r["stream"] for r in ranks])
            own = {"stream": ranks[0]["stream"], "samples": sum(int(r["samples"]) for r in ranks) // layout.world_size}
        else:
            own = ranks[layout.rank] if ranks is not None else {"stream": state["stream"], "samples": state["samples"]}
            stream.load_state_dict(own["stream"])
        step, epoch, samples_before = int(state["step"]), int(own["stream"]["epoch"]), int(own["samples"])
        restored = state if layout.is_main else {}
        if layout.is_main:
            run.truncate_metrics(step)
    else:
        if layout.is_main:
            run.prepare()
            if run.has_checkpoint():
                raise RunFolderError(f"{run.path}: already holds a run with checkpoints; continue it with "
                                     f"--resume {run.path} or choose another --out")
            if run.exists() and not restart:
                say(f"{run.path} holds a run that stopped before its first checkpoint: starting it again in place")
            run.create({"command": settings.name, **config, "total_steps": total_steps, "warmup_steps": warmup,
                        "steps_per_epoch": per_epoch, "world_size": layout.world_size,
                        "precision_used": precision.name})
    if sink is None:
        sink = run_sink(run, tensorboard=tensorboard, resumed_at=step, main=layout.is_main)
    trained: nn.Module = DistributedDataParallel(model) if layout.distributed else model
    if settings.compile:
        trained = torch.compile(trained, dynamic=True)  # type: ignore[assignment]
    generator = torch.Generator()
    if settings.workers > 0:
        stream.share_position()  # persistent workers follow the epochs (stream.py)
    loader = BatchLoader(_CarryErrors(items), batch_size=settings.batch_size, num_workers=settings.workers,
                         collate_fn=SkippingCollate(objective.collate_fn()), generator=generator,
                         **loader_settings(layout.device, settings.batch_size, settings.workers))
    samples = samples_before
    started, done_here = time.perf_counter(), 0
    bar = progress_bar(total=total_steps, initial=step, desc=settings.name, unit="step", dynamic_ncols=True,
               disable=not (progress and layout.is_main))
    skips = _Skips(layout, bar)
    skips.restore(restored)

    def observe() -> None:
        if observer is not None and layout.is_main:
            sink.scalars(step, observer.observe(step))

    if step == 0:
        observe()

    def checkpoint(consumed_in_epoch: int) -> None:
        own = {"stream": stream.state_dict(taken=consumed_in_epoch), "samples": samples}
        ranks = gather_objects(own, layout)
        records = skips.merged()
        if layout.is_main:
            run.save_checkpoint({
                "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "grad_scaler": precision.state_dict(), "stream": own["stream"],
                "samples": samples, "ranks": ranks, "schedule": {"total_steps": total_steps, "warmup_steps": warmup},
                **records, **(checkpoint_extra or {})}, step)

    last: dict[str, float] = {}
    unlogged: dict[str, torch.Tensor] | None = None  # losses of the last step when it logged no row
    timing = _Timing()
    stopped = False
    while step < total_steps and not stopped:
        items.set_epoch(epoch)
        generator.manual_seed(_loader_seed(settings.seed, epoch))
        consumed = 0  # scenarios of this epoch consumed since this iteration began (the stream adds its start)
        steps_before = step
        iterator = iter(loader)
        while step < total_steps:
            waiting = time.perf_counter()
            item = next(iterator, None)
            timing.waited += time.perf_counter() - waiting
            failed = item is not None and item.error is not None
            more, has_data, healthy = all_true([item is not None, item is not None and item.batch is not None,
                                                not failed], layout)
            if not healthy:
                if item is not None and item.error is not None:
                    raise item.error
                raise TrainingError("another rank stopped on a data error (its message says which)")
            if not more:
                break
            consumed += item.consumed
            samples += item.consumed
            skips.add(item)
            if not has_data:
                continue
            model.train()
            torch.manual_seed(step_seed(settings.seed, layout.rank, step + 1))
            decay.apply(step)
            losses = train_step(objective, trained, item.batch, layout.device, precision, optimizer,
                                settings.grad_clip_norm)
            scheduler.step()
            extra = objective.after_step(step + 1, total_steps)
            step += 1
            done_here += 1
            timing.steps += 1
            bar.update(1)
            unlogged = losses
            if step % settings.log_every == 0 or step == total_steps:
                # the only host reads of the loop's steps; under DDP each rank's loss is its share of the global
                # one: log the global values
                counted = {**logged_scalars(losses), "skipped": float(sum(skips.counts.values())),
                           "skipped_corrupt": float(skips.corrupt_total)}
                unlogged = None
                summed = mean_over_ranks(counted, layout, summed=("num_agents", "skipped", "skipped_corrupt"))
                skipped_now = {k: int(summed.pop(k)) for k in ("skipped", "skipped_corrupt")}
                last = summed
                rate = (samples - samples_before) / max(1e-9, time.perf_counter() - started) * layout.world_size
                bar.set_postfix({**{k: f"{v:.3f}" for k, v in last.items() if k != "num_agents"},
                                 "scen/s": f"{rate:.0f}"}, refresh=False)  # drawn by the next update
                sink.scalars(step, {"epoch": epoch, **{k: round(v, 6) for k, v in last.items()},
                                    "lr": optimizer.param_groups[0]["lr"],
                                    "weight_decay": optimizer.param_groups[0]["weight_decay"], **extra,
                                    "scenarios_per_s": round(rate, 2), **skipped_now, **timing.row()})
                timing = _Timing()
            if observer is not None and observer.due(step, total_steps):
                observe()
            stop_here = stop_after_steps is not None and done_here >= stop_after_steps
            if step % settings.checkpoint_every == 0 or step == total_steps or stop_here:
                checkpoint(consumed)
            if stop_here:
                stopped = True
                break
        if stopped or step >= total_steps:
            break
        if step == steps_before and stream.start == 0:
            raise TrainingError(f"epoch {epoch} gave no training step: every scenario was skipped "
                                f"({dict(skips.counts)})")
        epoch += 1
    bar.close()
    if unlogged is not None:  # the run stopped on a step without a row (--stop-after-steps): its own values
        last = logged_scalars(unlogged)
    sink.close()
    records = skips.merged()
    summary = {"steps": step, "total_steps": total_steps, "epochs_started": epoch + 1, "scenarios": samples,
               **records, "final": last, "finished": step >= total_steps,
               "wall_s_this_invocation": round(time.perf_counter() - started, 2), "world_size": layout.world_size}
    if layout.is_main:
        if records["skipped_corrupt"]:
            warn(f"--skip-corrupt skipped {records['skipped_corrupt']} corrupt sample(s) in this run, named in "
                 f"{run.path / 'summary.json'}")
        run.write_json("summary.json", summary)
    return summary
