"""What the training loop trains: an objective, the plug-in that makes one loop serve every kind of training.

The loop (loop.py) owns everything an objective should not have to think about: the epochs over a ShardStream,
the DataLoader and its workers, the exact stream position for resume, skip records, DDP, the optimizer and its
schedules, step seeds, logging and checkpoints. An objective says what is trained on:

- `items(stream)`: the stream's scenarios as training items, one item per scenario, so that the loop can count
  positions exactly (a `SkippedScenario` stands in for a scenario that gives nothing to train on; the stream's
  `SkippedSample` markers pass through);
- `collate_fn()`: items → one batch, or None when the batch holds nothing to train on; it runs in the DataLoader
  workers, so it must pickle without the objective (a partial of a module-level function, a small class);
- `move(batch, device)`, `losses(model, batch)` → {"loss": with graph, other scalars to log},
  `after_step(step, total_steps)` → values to log (e.g. the EMA update), and `module`: what is optimised and
  checkpointed (what DDP wraps).

Implementations: SmartPretrain (train/ssl/objective.py: window pairs, TCL + TRL, the momentum update),
Forecast-MAE's masked autoencoder (train/mae/objective.py, `--objective mae`: whole scenarios as items, the
backbone's tokens masked and reconstructed in `losses`; it refuses, when built, a backbone that is not a
`MaskedTokenBackbone` (train/backbones/base.py), naming it) and fine-tuning (train/tasks/finetune.py: downstream
samples, the backbone's own loss). A pre-training objective's registered plug-in (objective_plugin.py) says how a
run builds this object (`build_loop`) around the module it trains.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import torch
from smartpretrain.train.data.stream import ShardStream
from torch import nn


class EpochItems(Protocol):
    """An IterableDataset of one item per scenario of its stream's epoch."""

    def set_epoch(self, epoch: int) -> None: ...

    def __iter__(self) -> Iterator[Any]: ...


class Objective(ABC):
    """One way of turning a stream's scenarios into losses (module docstring)."""

    module: nn.Module  # what the loop optimises and checkpoints

    @abstractmethod
    def items(self, stream: ShardStream) -> EpochItems:
        """The training items of `stream`'s scenarios, one per scenario (skips marked, not dropped)."""

    @abstractmethod
    def collate_fn(self) -> Callable[[list[Any]], Any | None]:
        """Items → a batch, or None when it holds nothing to train on (picklable, run in DataLoader workers)."""

    @abstractmethod
    def move(self, batch: Any, device: torch.device) -> Any:
        """The batch on `device` (a new object)."""

    @abstractmethod
    def losses(self, model: nn.Module, batch: Any) -> dict[str, torch.Tensor]:
        """"loss" (with graph) plus detached scalars to log; `model` is `module` or its DDP wrapper."""

    def after_step(self, step: int, total_steps: int) -> dict[str, float]:
        """Called after each optimizer step (e.g. the EMA update); returns values to log."""
        return {}
