"""Scenarios from DataLoader workers to the main process through shared memory instead of the result pipe.

A decoded scenario is ~350 KB of arrays (a batch of 32, ~11 MB). Sent the default way, pickle copies them into one
bytes object, the worker writes it through a pipe in 64 KB pieces, the main process reads it back and copies the
arrays out of it again: four copies and hundreds of system calls per batch, in the only process that cannot be
parallelised (the main one). Here a worker copies a scenario's arrays once into a ring of shared memory of its own
(a tmpfs file under /dev/shm) and pickles only their place; the main process copies them out once, into arrays it
owns (writable, like pickled ones), and frees the space behind them.

What it guarantees:
- Same objects: the main process gets a Scenario equal to the worker's, field by field, arrays writable and owned.
- Never blocks, never overwrites: a worker writes only space the main process has released (it releases a
  scenario's space when it takes the next scenario of that worker, so the release is ordered after the copy by the
  pipe read in between); when the ring is full (the main process is behind, or a scenario is bigger than the
  ring) the scenario is pickled the default way.
- No leak in ordinary use: the main process removes a ring's file as soon as it has opened it, and closes its map
  once the worker has exited; a worker removes its file at exit if the main process never opened it. A worker
  killed before its first batch reached the main process leaves its file behind (what mosaicml-streaming's shared
  memory does too).
- Only the worker's own traffic: the reducer is registered in the worker process (multiprocessing's pickler, which
  DataLoader's result queue uses); the main process and workers of other datasets pickle as before. Where there is
  no /dev/shm, nothing is registered.
"""

from __future__ import annotations

import mmap
import os
import secrets
from collections import OrderedDict
from multiprocessing import util
from multiprocessing.reduction import ForkingPickler
from typing import Any

import numpy as np
from smartpretrain.schema.scenario import Scenario

RING_BYTES = 64 << 20  # per worker: a few batches of 32 AV2 scenarios with all tracks (~11 MB each)
HEADER = 64  # the released position (int64) written by the main process, padded to a cache line
ALIGN = 64
SHM_FOLDER = "/dev/shm"


class _Ring:
    """A worker's ring: `head` (bytes ever written, worker side) and the main process's `released` (header)."""

    def __init__(self) -> None:
        self.path = os.path.join(SHM_FOLDER, f"smartpretrain-{os.getpid()}-{secrets.token_hex(6)}")
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            # the space reserved now: a small /dev/shm (a container's default 64 MB) is an OSError here, and the
            # scenarios go the default way, instead of a SIGBUS at the first write past what tmpfs can hold
            os.posix_fallocate(fd, 0, HEADER + RING_BYTES)
            self.map = mmap.mmap(fd, HEADER + RING_BYTES)
        except OSError:
            _remove(self.path)
            raise
        finally:
            os.close(fd)
        self.released = np.frombuffer(self.map, dtype=np.int64, count=1)
        self.data = np.frombuffer(self.map, dtype=np.uint8, offset=HEADER)
        self.head = 0
        util.Finalize(self, _remove, (self.path,), exitpriority=10)

    def reduce(self, scenario: Scenario) -> tuple:
        """Pickle `scenario` as its place in the ring, or the default way when the ring has no room for it."""
        state = scenario.__dict__
        arrays = [(name, value) for name, value in state.items()
                  if isinstance(value, np.ndarray) and value.dtype.kind not in "OV"]
        sizes = [(value.nbytes + ALIGN - 1) // ALIGN * ALIGN for _, value in arrays]
        total = sum(sizes)
        start = self.head
        if start % RING_BYTES + total > RING_BYTES:  # never split: start at the ring's beginning
            start += RING_BYTES - start % RING_BYTES
        if total > RING_BYTES or start + total - int(self.released[0]) > RING_BYTES:
            return scenario.__reduce_ex__(5)
        offset, layout = start % RING_BYTES, []
        for (name, value), size in zip(arrays, sizes):
            target = np.ndarray(value.shape, value.dtype, buffer=self.data, offset=offset)
            np.copyto(target, value)
            layout.append((name, value.dtype.str, value.shape, offset - start % RING_BYTES))
            offset += size
        self.head = start + total
        rest = {name: value for name, value in state.items() if name not in dict(arrays)}
        return _rebuild, (self.path, os.getpid(), start, total, rest, tuple(layout))


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass  # the main process opened it and removed it already


_ring: _Ring | None = None


def install() -> bool:
    """In a DataLoader worker: send this process's scenarios through a ring of its own from now on (once per
    process). False where shared memory cannot be had (then they are pickled the default way)."""
    global _ring
    if _ring is not None:
        return True
    if not os.path.isdir(SHM_FOLDER):
        return False
    try:
        _ring = _Ring()
    except OSError:
        return False
    ForkingPickler.register(Scenario, _ring.reduce)
    return True


class _Attached:
    """A worker's ring as the main process sees it, and the space it will release when it takes the next scenario."""

    def __init__(self, path: str, pid: int) -> None:
        fd = os.open(path, os.O_RDWR)
        try:
            self.map = mmap.mmap(fd, HEADER + RING_BYTES)
        finally:
            os.close(fd)
        _remove(path)  # mapped by both processes now: the name is no longer needed
        self.pid = pid
        self.released = np.frombuffer(self.map, dtype=np.int64, count=1)
        self.data = np.frombuffer(self.map, dtype=np.uint8, offset=HEADER)
        self.pending = 0

    def close(self) -> None:
        del self.released, self.data
        self.map.close()


_attached: OrderedDict[str, _Attached] = OrderedDict()


def _rebuild(path: str, pid: int, start: int, total: int, rest: dict, layout: tuple) -> Scenario:
    """In the main process: the scenario a worker put in its ring, copied out into arrays of its own."""
    ring = _attached.get(path)
    if ring is None:
        _close_exited()
        ring = _attached[path] = _Attached(path, pid)
    ring.released[0] = ring.pending  # the previous scenario's space: copied out before this message was read
    offset = start % RING_BYTES
    owned = ring.data[offset:offset + total].copy()
    ring.pending = start + total
    state: dict[str, Any] = dict(rest)
    for name, dtype, shape, at in layout:
        state[name] = np.ndarray(shape, dtype, buffer=owned, offset=at)
    scenario = object.__new__(Scenario)
    scenario.__dict__.update(state)
    return scenario


def _close_exited() -> None:
    """Close the maps of rings whose worker has exited (each epoch's workers are new processes)."""
    for path, ring in list(_attached.items()):
        try:
            os.kill(ring.pid, 0)
        except ProcessLookupError:
            ring.close()
            del _attached[path]
        except PermissionError:
            pass
