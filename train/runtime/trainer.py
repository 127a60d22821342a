"""The training loop as a small object: `restore` (a checkpoint, or a new run folder), `open` (sink, loader, progress),
`fit` (epochs of `step`s, each optimizer step with its logging and checkpoints), `finish` (the summary).

loop.py's docstring is the contract this class keeps: one item per scenario and exact stream positions, the same
number of steps on every rank with one agreement all-reduce per step, step seeds for exact resume, no host read
inside a step except on the steps that log, skips counted and named; a step with a non-finite loss or gradient
changes nothing and stops the run or is skipped (nonfinite.py); a resume refuses changed shard sets
(resume_check.py) and writes into the folder it resumes.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from smartpretrain.schema.progress import progress_bar
from smartpretrain.train.data.loader import BatchLoader, loader_settings
from smartpretrain.train.data.sources import run_sources
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.runtime.batches import CarryErrors, SkippingCollate, StepBatch
from smartpretrain.train.runtime.launch import Launch, all_true, gather_objects, mean_over_ranks
from smartpretrain.train.runtime.loop_settings import LoopSettings, loader_seed, schedule_length, step_seed
from smartpretrain.train.runtime.metrics_sink import MetricsSink, run_sink
from smartpretrain.train.runtime.nonfinite import NonFiniteGuard
from smartpretrain.train.runtime.objective import Objective
from smartpretrain.train.runtime.observer import StepObserver
from smartpretrain.train.runtime.optim import build_optimizer
from smartpretrain.train.runtime.per_source import SourceTally
from smartpretrain.train.runtime.precision import Precision, enable_tf32, resolve_precision
from smartpretrain.train.runtime.resume_check import shard_set_changes, shard_set_records
from smartpretrain.train.runtime.run_folder import RunFolder, RunFolderError, load_checkpoint
from smartpretrain.train.runtime.skips import SkipRecords
from smartpretrain.train.runtime.step import Timing, logged_scalars, train_step
from torch import nn
from torch.nn.parallel import DistributedDataParallel


class TrainingError(RuntimeError):
    """A run that cannot go on for a reason of its data or setup (the message says which); no traceback needed."""


def resume_point(resume: Any, say: Callable[[str], None]) -> Any:
    """The checkpoint to resume from, or None to start the run again from step 0: a run folder that holds no
    checkpoint at all stopped before its first one (e.g. on a corrupt shard), so there is nothing to lose."""
    target = Path(resume)
    folder = RunFolder(target if target.is_dir() else target.parent.parent)
    if (target.is_dir() or target.name == "last.pt") and not folder.has_checkpoint():
        say(f"{folder.path} has no checkpoint (the run stopped before its first one): starting it again from "
            f"step 0 with its stored config")
        return None
    return resume


class Trainer:
    """Trains `objective.module` on `objective.items(stream)` into the run folder `run` (module docstring)."""

    def __init__(self, objective: Objective, stream: ShardStream, settings: LoopSettings, run: RunFolder,
                 layout: Launch, *, config: dict[str, Any], checkpoint_extra: dict[str, Any] | None = None) -> None:
        self.objective, self.stream, self.settings, self.run, self.layout = objective, stream, settings, run, layout
        self.config, self.checkpoint_extra = config, dict(checkpoint_extra or {})
        self.model = objective.module
        self.model.to(layout.device)
        self.precision = Precision(resolve_precision(settings.precision, layout.device), layout.device)
        enable_tf32(layout.device)
        stream.yield_skips = True  # one item per stream position (loop.py's docstring)
        self.items = objective.items(stream)
        self.per_source = SourceTally(run_sources(stream))  # tcl/<dataset>, ... (runtime/per_source.py)
        self.per_epoch, total_steps, warmup = schedule_length(stream, settings)
        self._schedule(total_steps, warmup)
        self.guard = NonFiniteGuard(self.model, self.precision, layout, settings.on_nonfinite)
        self.steps_done, self.epoch, self.samples_before = 0, 0, 0
        self.restored: dict[str, Any] = {}
        self.last: dict[str, float] = {}
        self.unlogged: dict[str, torch.Tensor] | None = None  # losses of the last step when it logged no row
        self.done_here = 0
        self.stop_after_steps: int | None = None

    def _schedule(self, total_steps: int, warmup: int) -> None:
        """The optimizer and its schedules over `total_steps` (a resume on another world size keeps the run's)."""
        settings = self.settings
        self.total_steps, self.warmup = total_steps, warmup
        self.optimizer, self.scheduler, self.decay = build_optimizer(
            [self.model], lr=settings.lr, weight_decay=settings.weight_decay, total_steps=total_steps,
            warmup_steps=warmup, warmup_start_lr=settings.warmup_start_lr, final_lr=settings.final_lr,
            final_weight_decay=settings.final_weight_decay, fused=self.layout.device.type == "cuda")

    def say(self, message: str) -> None:
        if self.layout.is_main:
            print(message, file=sys.stderr, flush=True)

    def warn(self, message: str) -> None:
        self.say(f"warning: {message}")

    # --- restore ------------------------------------------------------------------------------------------------

    def restore(self, resume: Any = None) -> None:
        """Continue from `resume` (a run folder or checkpoint; a folder without any checkpoint starts again from
        step 0), or start a new run: a folder whose run has checkpoints is refused, one whose run stopped before
        its first checkpoint is started again in place."""
        restart = resume is not None and resume_point(resume, self.say) is None
        if restart:
            resume = None
        if resume is not None:
            self._load(resume)
        elif self.layout.is_main:
            self._create(restart)

    def _load(self, resume: Any) -> None:
        state = load_checkpoint(resume, warn=self.warn)
        self._check_shard_sets(resume, state)
        ranks = state.get("ranks")
        elastic = ranks is not None and len(ranks) != self.layout.world_size
        if elastic:  # the run's step schedule, kept (loop.py's docstring: elastic resume)
            planned = state.get("schedule") or self.run.read_config()
            self._schedule(int(planned["total_steps"]), int(planned["warmup_steps"]))
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.precision.load_state_dict(state.get("grad_scaler", {}))
        if elastic:  # every saving rank's position together; the per-rank count restarts from their mean
            self.stream.load_state_dict([r["stream"] for r in ranks])
            own = {"stream": ranks[0]["stream"],
                   "samples": sum(int(r["samples"]) for r in ranks) // self.layout.world_size}
        else:
            own = ranks[self.layout.rank] if ranks is not None else {"stream": state["stream"],
                                                                      "samples": state["samples"]}
            self.stream.load_state_dict(own["stream"])
        self.steps_done, self.epoch = int(state["step"]), int(own["stream"]["epoch"])
        self.samples_before = int(own["samples"])
        self.restored = state if self.layout.is_main else {}
        if self.layout.is_main:
            self.guard.restore(state)
            self._remove_stale_temporaries()
            self._update_config()
            self.run.truncate_metrics(self.steps_done)

    def _check_shard_sets(self, resume: Any, state: dict[str, Any]) -> None:
        """Refuse to resume on shard sets whose contents changed since the checkpoint (resume_check.py)."""
        saved = state.get("shard_sets")
        if saved is None:
            self.warn(f"{resume}: a checkpoint from before shard-set digests: the shard sets are not checked")
        changes = shard_set_changes(saved, shard_set_records(self.stream))
        if changes:
            raise RunFolderError(f"{resume}: {'; '.join(changes)}: the shards changed since step {state['step']} "
                                 f"(re-converted or replaced?), so this resume would not continue the same run; "
                                 f"put back the shards it was started with, or start a new run with another --out")

    def _update_config(self) -> None:
        """config.json of a resumed run names the folder it is in now (a copied or moved run) and the options that
        may change on a resume (resume_check.py); what the run derived when it started stays."""
        stored = self.run.read_config()
        updated = {**stored, **self.config}
        if updated != stored:
            if stored.get("out") != updated.get("out"):
                self.say(f"note: {self.run.path} was started as {stored.get('out')}; resuming it here (its "
                         f"config.json's out updated)")
            self.run.write_json("config.json", updated)

    def _remove_stale_temporaries(self) -> None:
        removed = self.run.remove_stale_temporaries()
        if removed:
            self.say(f"removed {len(removed)} temporary file(s) an interrupted write left in {self.run.path}: "
                     f"{', '.join(p.name for p in removed)}")

    def _create(self, restart: bool) -> None:
        run = self.run
        run.prepare()
        if run.has_checkpoint():
            raise RunFolderError(f"{run.path}: already holds a run with checkpoints; continue it with "
                                 f"--resume {run.path} or choose another --out")
        if run.exists() and not restart:
            self.say(f"{run.path} holds a run that stopped before its first checkpoint: starting it again in place")
        self._remove_stale_temporaries()
        run.create({"command": self.settings.name, **self.config, "total_steps": self.total_steps,
                    "warmup_steps": self.warmup, "steps_per_epoch": self.per_epoch,
                    "world_size": self.layout.world_size, "precision_used": self.precision.name})

    # --- open ---------------------------------------------------------------------------------------------------

    def open(self, *, progress: bool = True, tensorboard: bool | None = None, sink: MetricsSink | None = None,
             observer: StepObserver | None = None) -> None:
        """What the steps write to and read from: the metrics sink, the trained (DDP, compiled) module, the
        loader, the progress bar, the skip records; and the observer's step-0 values of a fresh run."""
        layout, settings = self.layout, self.settings
        self.sink = sink if sink is not None else run_sink(self.run, tensorboard=tensorboard,
                                                           resumed_at=self.steps_done, main=layout.is_main)
        self.observer = observer
        trained: nn.Module = DistributedDataParallel(self.model) if layout.distributed else self.model
        if settings.compile:
            trained = torch.compile(trained, dynamic=True)  # type: ignore[assignment]
        self.trained = trained
        self.generator = torch.Generator()
        if settings.workers > 0:
            self.stream.share_position()  # persistent workers follow the epochs (stream.py)
        self.loader = BatchLoader(CarryErrors(self.items), batch_size=settings.batch_size,
                                  num_workers=settings.workers,
                                  collate_fn=SkippingCollate(self.objective.collate_fn()), generator=self.generator,
                                  **loader_settings(layout.device, settings.batch_size, settings.workers))
        self.samples = self.samples_before
        self.started = time.perf_counter()
        self.bar = progress_bar(total=self.total_steps, initial=self.steps_done, desc=settings.name, unit="step",
                                dynamic_ncols=True, disable=not (progress and layout.is_main))
        self.skips = SkipRecords(layout, self.bar)
        self.skips.restore(self.restored)
        self.timing = Timing()
        if self.steps_done == 0:
            self.observe()

    def observe(self) -> None:
        if self.observer is not None and self.layout.is_main:
            self.sink.scalars(self.steps_done, self.observer.observe(self.steps_done))

    # --- fit: epochs of steps -----------------------------------------------------------------------------------

    def fit(self, stop_after_steps: int | None = None) -> dict[str, Any]:
        """Train to the end of the schedule, or for `stop_after_steps` steps of this invocation (with a checkpoint,
        schedules unchanged: time-boxed jobs; a resume continues); returns the summary (finish)."""
        self.stop_after_steps = stop_after_steps
        while self.steps_done < self.total_steps:
            if self._epoch():
                break
            if self.steps_done >= self.total_steps:
                break
            self.epoch += 1
        return self.finish()

    def _epoch(self) -> bool:
        """One pass over the rank's epoch (or what is left of it); True when the run stops here (stop_after_steps)."""
        self.items.set_epoch(self.epoch)
        self.generator.manual_seed(loader_seed(self.settings.seed, self.epoch))
        consumed = 0  # scenarios of this epoch consumed since this iteration began (the stream adds its start)
        steps_before = self.steps_done
        iterator = iter(self.loader)
        while self.steps_done < self.total_steps:
            agreed = self._next_agreed(iterator)
            if agreed is None:
                break
            item, has_data = agreed
            consumed += item.consumed
            self.samples += item.consumed
            self.skips.add(item)
            if not has_data:
                continue
            self.step(item.batch, item.scenario_ids)
            if self.observer is not None and self.observer.due(self.steps_done, self.total_steps):
                self.observe()
            stop_here = self.stop_after_steps is not None and self.done_here >= self.stop_after_steps
            if self.steps_done % self.settings.checkpoint_every == 0 or self.steps_done == self.total_steps \
                    or stop_here:
                self.checkpoint(consumed)
            if stop_here:
                return True
        if self.steps_done < self.total_steps and self.steps_done == steps_before and self.stream.start == 0:
            raise TrainingError(f"epoch {self.epoch} gave no training step: every scenario was skipped "
                                f"({dict(self.skips.counts)})")
        return False

    def _next_agreed(self, iterator: Iterator[StepBatch]) -> tuple[StepBatch, bool] | None:
        """(the next batch, whether every rank has something to train on), or None when some rank has none left:
        one small all-reduce per step, so the ranks skip, stop and fail on a data error together."""
        waiting = time.perf_counter()
        item = next(iterator, None)
        self.timing.waited += time.perf_counter() - waiting
        failed = item is not None and item.error is not None
        more, has_data, healthy = all_true([item is not None, item is not None and item.batch is not None,
                                            not failed], self.layout)
        if not healthy:
            if item is not None and item.error is not None:
                raise item.error
            raise TrainingError("another rank stopped on a data error (its message says which)")
        return (item, has_data) if more else None

    def step(self, batch: Any, scenario_ids: list[str] | None = None) -> None:
        """One optimizer step on `batch` (seeded by the run's seed, the rank and the step), then its metrics row
        when the step logs one. A non-finite step changes nothing; `scenario_ids` (the batch's) name it."""
        self.model.train()
        torch.manual_seed(step_seed(self.settings.seed, self.layout.rank, self.steps_done + 1))
        self.decay.apply(self.steps_done)
        losses = train_step(self.objective, self.trained, batch, self.layout.device, self.precision, self.optimizer,
                            self.settings.grad_clip_norm, guard=self.guard)
        codes = self.guard.last
        self.guard.note(self.steps_done + 1, list(scenario_ids or ()), codes)
        self.per_source.add(losses, bad=codes[0] != 0)
        self.scheduler.step()
        extra = self.objective.after_step(self.steps_done + 1, self.total_steps)
        self.steps_done += 1
        self.done_here += 1
        self.timing.steps += 1
        self.bar.update(1)
        self.unlogged = losses
        if self.steps_done % self.settings.log_every == 0 or self.steps_done == self.total_steps:
            self.log(losses, extra)

    def log(self, losses: dict[str, torch.Tensor], extra: dict[str, float]) -> None:
        """A metrics row: the only host reads of the loop's steps; under DDP each rank's loss is its share of the
        global one: log the global values."""
        layout, skips = self.layout, self.skips
        self.guard.read()  # a bad step since the last row: stop here (before the row), or count it
        counted = {**logged_scalars(losses), "skipped": float(sum(skips.counts.values())),
                   "skipped_corrupt": float(skips.corrupt_total)}
        self.unlogged = None
        summed = mean_over_ranks(counted, layout, summed=("num_agents", "skipped", "skipped_corrupt"))
        skipped_now = {k: int(summed.pop(k)) for k in ("skipped", "skipped_corrupt")}
        if self.guard.total:  # a column from the first skipped step on (the same total on every rank)
            skipped_now["skipped_steps"] = self.guard.total
        self.last = summed
        rate = (self.samples - self.samples_before) / max(1e-9, time.perf_counter() - self.started) * layout.world_size
        self.bar.set_postfix({**{k: f"{v:.3f}" for k, v in self.last.items() if k != "num_agents"},
                              "scen/s": f"{rate:.0f}"}, refresh=False)  # drawn by the next update
        by_source = self.per_source.row(layout)
        self.sink.scalars(self.steps_done, {"epoch": self.epoch, **{k: round(v, 6) for k, v in self.last.items()},
                                            **{k: round(v, 6) for k, v in by_source.items()},
                                            "lr": self.optimizer.param_groups[0]["lr"],
                                            "weight_decay": self.optimizer.param_groups[0]["weight_decay"], **extra,
                                            "scenarios_per_s": round(rate, 2), **skipped_now, **self.timing.row()})
        self.timing = Timing()

    # --- checkpoint, finish -------------------------------------------------------------------------------------

    def checkpoint(self, consumed_in_epoch: int) -> None:
        """Weights, optimizer, schedules and every rank's stream position (a collective: all ranks call it); never
        after a step `--on-nonfinite stop` stops at."""
        self.guard.read()
        own = {"stream": self.stream.state_dict(taken=consumed_in_epoch), "samples": self.samples}
        ranks = gather_objects(own, self.layout)
        records = {**self.skips.merged(), **self.guard.merged()}
        if self.layout.is_main:
            self.run.save_checkpoint({
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "grad_scaler": self.precision.state_dict(),
                "stream": own["stream"], "samples": self.samples, "ranks": ranks,
                "schedule": {"total_steps": self.total_steps, "warmup_steps": self.warmup}, **records,
                "shard_sets": shard_set_records(self.stream), **self.checkpoint_extra}, self.steps_done)

    def finish(self) -> dict[str, Any]:
        """The run summary (also summary.json); the corrupt samples skipped are named there."""
        self.guard.read()
        self.bar.close()
        if self.unlogged is not None:  # the run stopped on a step without a row (--stop-after-steps): its own values
            self.last = logged_scalars(self.unlogged)
        self.sink.close()
        records = {**self.skips.merged(), **self.guard.merged()}
        summary = {"steps": self.steps_done, "total_steps": self.total_steps, "epochs_started": self.epoch + 1,
                   "scenarios": self.samples, **records, "final": self.last,
                   "finished": self.steps_done >= self.total_steps,
                   "wall_s_this_invocation": round(time.perf_counter() - self.started, 2),
                   "world_size": self.layout.world_size}
        if self.layout.is_main:
            if records["skipped_steps"]:
                self.warn(f"--on-nonfinite skip skipped {sum(records['skipped_steps'].values())} step(s) in this run, "
                          f"named in {self.run.path / 'summary.json'}")
            if records["skipped_corrupt"]:
                self.warn(f"--skip-corrupt skipped {records['skipped_corrupt']} corrupt sample(s) in this run, named "
                          f"in {self.run.path / 'summary.json'}")
            self.run.write_json("summary.json", summary)
        return summary
