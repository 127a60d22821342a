"""A DataLoader whose workers hand batches to the trainer as pickled numpy arrays instead of shared-memory tensors.

torch sends every tensor of a worker's batch through a shared-memory file of its own, a fixed cost per tensor that
made a batch of ~20 tensors cost more to cross than to build, and one DataLoader worker slower than none; the same
batch pickled by value as numpy arrays crosses ~20x faster (bench/README.md, "Figures behind the code"). So in
the worker every tensor of the batch is wrapped as a numpy array (zero-copy), and the
main process turns them back into tensors (zero-copy again). Batches are pytrees of dicts, lists, tuples and
dataclasses; numpy arrays that were numpy in the batch stay numpy. Only this in-memory hand-off is pickled,
never anything on disk.

For a CUDA device (`loader_settings`): the tensors are copied into pinned (page-locked) memory by DataLoader's
pin thread, off the training loop — here it also unpacks the numpy hand-off, since DataLoader pins only what it
recognises as tensors — so that the trainer's `non_blocking` copies to the GPU overlap with queued work; the
workers persist across epochs (no process start-up per epoch; the stream publishes its epoch and start position
to them, stream.py); each worker keeps `prefetch_factor` batches ready, sized from the batch (`prefetch_factor`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from smartpretrain.schema.parent_watch import watch_parent
from torch.utils.data import DataLoader, Dataset


class _TensorAsArray:
    """A tensor travelling as a numpy array (the marker says to turn it back into a tensor)."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray) -> None:
        self.array = array

    def __getstate__(self) -> np.ndarray:
        return self.array

    def __setstate__(self, array: np.ndarray) -> None:
        self.array = array


def _map_tree(tree: Any, leaf: Callable[[Any], Any]) -> Any:
    if isinstance(tree, dict):
        return {key: _map_tree(value, leaf) for key, value in tree.items()}
    if isinstance(tree, list):
        return [_map_tree(value, leaf) for value in tree]
    if isinstance(tree, tuple) and not hasattr(tree, "_fields"):
        return tuple(_map_tree(value, leaf) for value in tree)
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        out = object.__new__(type(tree))
        for name, value in vars(tree).items():
            object.__setattr__(out, name, _map_tree(value, leaf))
        return out
    return leaf(tree)


def _tensor_to_array(value: Any) -> Any:
    # bfloat16 and friends have no numpy dtype: those few stay tensors and take torch's path.
    if isinstance(value, torch.Tensor) and value.device.type == "cpu" and not value.requires_grad:
        try:
            return _TensorAsArray(value.numpy())
        except TypeError:
            return value
    return value


def _array_to_tensor(value: Any) -> Any:
    return torch.from_numpy(value.array) if isinstance(value, _TensorAsArray) else value


def pack_batch(batch: Any) -> Any:
    """In the worker: tensors → marked numpy arrays."""
    return _map_tree(batch, _tensor_to_array)


def unpack_batch(batch: Any) -> Any:
    """In the trainer: marked numpy arrays → tensors."""
    return _map_tree(batch, _array_to_tensor)


def _pin(value: Any) -> Any:
    return value.pin_memory() if isinstance(value, torch.Tensor) else value


def pin_batch(batch: Any) -> Any:
    """Every tensor of the batch in pinned memory (a copy of each)."""
    return _map_tree(batch, _pin)


@dataclasses.dataclass
class _Handoff:
    """A batch between the collate and the trainer: `packed` (numpy leaves, from a worker) or not. DataLoader's
    pin step calls `pin_memory()` on objects that have one: this one unpacks and pins the whole tree."""

    tree: Any
    packed: bool

    def pin_memory(self) -> _Handoff:
        return _Handoff(pin_batch(self.open()), packed=False)

    def open(self) -> Any:
        return unpack_batch(self.tree) if self.packed else self.tree


class _HandoffCollate:
    """collate_fn: the real collate, then `pack_batch` in workers (a class, so it pickles for spawn workers)."""

    def __init__(self, collate: Callable[[list], Any], pack: bool) -> None:
        self.collate, self.pack = collate, pack

    def __call__(self, samples: list) -> _Handoff:
        batch = self.collate(samples)
        return _Handoff(pack_batch(batch) if self.pack else batch, packed=self.pack)


# Scenarios the workers of one loader keep ready between them (prefetch_factor): enough batches in flight to ride
# out a slow shard read or a large scene when batches are small, bounded so that large batches do not pile up.
PREFETCH_SCENARIOS = 256
MAX_PREFETCH_FACTOR = 8


def prefetch_factor(batch_size: int, num_workers: int) -> int:
    """Batches each worker keeps ready: PREFETCH_SCENARIOS over all workers, between 2 (DataLoader's default) and
    MAX_PREFETCH_FACTOR."""
    wanted = math.ceil(PREFETCH_SCENARIOS / max(1, batch_size * num_workers))
    return max(2, min(MAX_PREFETCH_FACTOR, wanted))


def loader_settings(device: torch.device, batch_size: int, num_workers: int) -> dict[str, Any]:
    """DataLoader options for training on `device`: pinned memory for CUDA (whose copies are then non_blocking),
    persistent workers and a prefetch sized from the batch when there are workers."""
    settings: dict[str, Any] = {"pin_memory": device.type == "cuda"}
    if num_workers > 0:
        settings["persistent_workers"] = True
        settings["prefetch_factor"] = prefetch_factor(batch_size, num_workers)
    return settings


class WatchParent:
    """worker_init_fn: the worker dies with the trainer that started it (schema/parent_watch.py: after `kill -9` or
    SIGTERM of sp-train every DataLoader worker was still alive 28 minutes later), then runs `then` if given."""

    def __init__(self, parent_pid: int, then: Callable[[int], None] | None = None) -> None:
        self.parent_pid, self.then = parent_pid, then

    def __call__(self, worker_id: int) -> None:
        watch_parent(self.parent_pid)
        if self.then is not None:
            self.then(worker_id)


class BatchLoader:
    """`DataLoader(dataset, batch_size, num_workers, collate_fn, **options)` with the numpy hand-off when there are
    workers, and pinning that understands it (`pin_memory=True`); its workers die with the process that made it.

    Iterating yields the collate's batches with tensors, exactly as a plain DataLoader would.
    """

    def __init__(self, dataset: Dataset, *, batch_size: int, collate_fn: Callable[[list], Any], num_workers: int = 0,
                 **loader_options: Any) -> None:
        self.num_workers = int(num_workers)
        self.pin_memory = bool(loader_options.get("pin_memory", False))
        self.wrapped = self.num_workers > 0 or self.pin_memory
        collate = _HandoffCollate(collate_fn, pack=self.num_workers > 0) if self.wrapped else collate_fn
        if self.num_workers > 0:
            loader_options["worker_init_fn"] = WatchParent(os.getpid(), loader_options.get("worker_init_fn"))
        self.loader = DataLoader(dataset, batch_size=batch_size, num_workers=self.num_workers, collate_fn=collate,
                                 **loader_options)

    def __iter__(self) -> Iterator[Any]:
        if not self.wrapped:
            yield from self.loader
            return
        for handoff in self.loader:
            yield handoff.open()
