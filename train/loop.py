"""The training loop shared by pre-training and fine-tuning: epochs over a ShardStream, AdamW, checkpoints, resume.

One item per scenario flows through the loader (a `SkippedScenario` stands in for one that gave nothing to train
on), and the loader's batch size is the stream's, so every batch is exactly one chunk of the rank's sample order
and the number of scenarios consumed — the stream state a checkpoint stores — is exact even when scenarios are
skipped or DataLoader workers run ahead. Under DDP every rank runs exactly `total_steps` optimizer steps (an epoch
that ends early on one rank, e.g. after `--skip-corrupt` skipped a shard, rolls into the next epoch), so the
collectives inside forward and backward always pair up; and all ranks agree each step (one small all-reduce)
on whether every rank has something to train on and whether to go on, so they skip a batch without pairs
together and stay on the same batch index.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import IterableDataset
from tqdm import tqdm

from .launch import Launch, all_true, mean_over_ranks
from .loader import BatchLoader
from .optim import build_optimizer
from .pairs import SkippedScenario
from .run_folder import RunFolder, load_checkpoint
from .stream import ShardStream


@dataclass
class StepBatch:
    """One loader batch: the collated training items (None if there were none) and the stream bookkeeping."""

    batch: Any
    consumed: int  # scenarios of the stream this batch used up (trained on or skipped)
    skipped: dict[str, int]


class SkippingCollate:
    """Loader collate: drop the skip markers (counting them by reason), collate the rest with `collate`."""

    def __init__(self, collate: Callable[[list], Any], is_empty: Callable[[Any], bool] = lambda _: False) -> None:
        self.collate, self.is_empty = collate, is_empty

    def __call__(self, items: Sequence[Any]) -> StepBatch:
        kept = [item for item in items if not isinstance(item, SkippedScenario)]
        skipped = Counter(item.reason for item in items if isinstance(item, SkippedScenario))
        batch = self.collate(kept) if kept else None
        if batch is not None and self.is_empty(batch):
            batch = None
        return StepBatch(batch, len(items), dict(skipped))


class Objective(Protocol):
    """What the loop trains: `module` (optimised and checkpointed) and how a batch becomes losses."""

    module: nn.Module

    def move(self, batch: Any, device: torch.device) -> Any: ...

    def losses(self, model: nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """"loss" (with graph) plus detached values to log; `model` is `module` or its DDP wrapper."""

    def after_step(self, step: int, total_steps: int) -> dict[str, float]:
        """Called after each optimizer step (e.g. the EMA update); returns values to log."""


@dataclass
class LoopSettings:
    epochs: int
    max_steps: int | None
    batch_size: int
    lr: float
    weight_decay: float
    warmup_steps: int | None  # None: 5% of the run
    workers: int
    checkpoint_every: int
    log_every: int
    seed: int
    name: str  # progress bar label and the config's "command"

    @classmethod
    def of(cls, config: Any, name: str) -> LoopSettings:
        """The loop's settings from a run config that has fields of the same names (pretrain, finetune)."""
        names = [f.name for f in dataclasses.fields(cls) if f.name != "name"]
        return cls(**{n: getattr(config, n) for n in names}, name=name)


def _rng_state() -> dict[str, torch.Tensor]:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def _set_rng_state(state: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def schedule_length(stream: ShardStream, settings: LoopSettings) -> tuple[int, int, int]:
    """(steps per epoch, total steps, warm-up steps) of a run."""
    per_epoch = max(1, math.ceil(len(stream) / settings.batch_size))
    total = per_epoch * settings.epochs
    if settings.max_steps is not None:
        total = min(total, settings.max_steps)
    warmup = settings.warmup_steps if settings.warmup_steps is not None else max(1, total // 20)
    return per_epoch, total, warmup


def run_loop(objective: Objective, stream: ShardStream, items: IterableDataset, collate: SkippingCollate,
             settings: LoopSettings, run: RunFolder, layout: Launch, *, config: dict[str, Any],
             resume: Any = None, stop_after_steps: int | None = None, progress: bool = True,
             checkpoint_extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train `objective.module` on `items` (which iterates `stream`); returns the run summary (also summary.json).

    `items` must have `set_epoch(epoch)`. `stop_after_steps`: leave after this many steps of this invocation with a
    checkpoint, schedules unchanged (time-boxed jobs; a resume continues).
    """
    model = objective.module
    model.to(layout.device)
    per_epoch, total_steps, warmup = schedule_length(stream, settings)
    optimizer, scheduler = build_optimizer([model], lr=settings.lr, weight_decay=settings.weight_decay,
                                           total_steps=total_steps, warmup_steps=warmup)
    step, epoch, samples_before = 0, 0, 0
    if resume is not None:
        state = load_checkpoint(resume)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        stream.load_state_dict(state["stream"])
        _set_rng_state(state["rng"])
        step, epoch, samples_before = int(state["step"]), int(state["stream"]["epoch"]), int(state["samples"])
        if layout.is_main:
            run.truncate_metrics(step)
    elif layout.is_main:
        run.create({"command": settings.name, **config, "total_steps": total_steps, "warmup_steps": warmup,
                    "steps_per_epoch": per_epoch, "world_size": layout.world_size})
    trained: nn.Module = DistributedDataParallel(model) if layout.distributed else model
    loader = BatchLoader(items, batch_size=settings.batch_size, num_workers=settings.workers, collate_fn=collate)
    skipped: Counter = Counter()
    samples = samples_before
    started, done_here = time.perf_counter(), 0
    bar = tqdm(total=total_steps, initial=step, desc=settings.name, unit="step", dynamic_ncols=True,
               disable=not (progress and layout.is_main))

    def checkpoint(consumed_in_epoch: int) -> None:
        if layout.is_main:
            run.save_checkpoint({
                "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "stream": stream.state_dict(taken=consumed_in_epoch),
                "rng": _rng_state(), "samples": samples, **(checkpoint_extra or {})}, step)

    last: dict[str, float] = {}
    stopped = False
    while step < total_steps and not stopped:
        items.set_epoch(epoch)  # type: ignore[attr-defined]
        consumed = 0  # scenarios of this epoch consumed since this iteration began (the stream adds its start)
        steps_before = step
        iterator = iter(loader)
        while step < total_steps:
            item = next(iterator, None)
            more, has_data = all_true([item is not None, item is not None and item.batch is not None], layout)
            if not more:
                break
            consumed += item.consumed
            samples += item.consumed
            skipped.update(item.skipped)
            if not has_data:
                continue
            model.train()
            losses = objective.losses(trained, objective.move(item.batch, layout.device))
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            optimizer.step()
            scheduler.step()
            extra = objective.after_step(step + 1, total_steps)
            step += 1
            done_here += 1
            bar.update(1)
            last = {name: float(value.detach()) for name, value in losses.items() if value.ndim == 0}
            if step % settings.log_every == 0 or step == total_steps:
                # under DDP each rank's loss is its share of the global one: log the global values
                last = mean_over_ranks(last, layout, summed=("num_agents",))
                rate = (samples - samples_before) / max(1e-9, time.perf_counter() - started) * layout.world_size
                bar.set_postfix({**{k: f"{v:.3f}" for k, v in last.items() if k != "num_agents"},
                                 "scen/s": f"{rate:.0f}"})
                if layout.is_main:
                    run.log({"step": step, "epoch": epoch, **{k: round(v, 6) for k, v in last.items()},
                             "lr": optimizer.param_groups[0]["lr"], **extra, "scenarios_per_s": round(rate, 2)})
            stop_here = stop_after_steps is not None and done_here >= stop_after_steps
            if step % settings.checkpoint_every == 0 or step == total_steps or stop_here:
                checkpoint(consumed)
            if stop_here:
                stopped = True
                break
        if stopped or step >= total_steps:
            break
        if step == steps_before and stream.start == 0:
            raise RuntimeError(f"epoch {epoch} gave no training step: every scenario was skipped "
                               f"({dict(skipped)})")
        epoch += 1
    bar.close()
    summary = {"steps": step, "total_steps": total_steps, "epochs_started": epoch + 1, "scenarios": samples,
               "skipped": dict(skipped), "final": last, "finished": step >= total_steps,
               "wall_s_this_invocation": round(time.perf_counter() - started, 2), "world_size": layout.world_size}
    if layout.is_main:
        run.write_json("summary.json", summary)
    return summary
