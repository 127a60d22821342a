"""A DDP-safe, resumable stream of scenarios from one or many shard sets, mixed together.

Why not webdataset: measured here (DESIGN §5), splitting by shard makes uneven ranks that hang DDP, epoch length
counts per worker, the shard order repeats every epoch and there is no mid-epoch resume. This stream plans every
epoch at the SAMPLE level from the manifests' counts alone, before any shard is read:

1. Order. The epoch's global order is a list of (shard, member) and a pure function of (seed, epoch): each source's
   shards in a shuffled order, each shard's members permuted, the per-shard runs ("pieces") of all sources
   shuffled together ("mix all, no balancing"), then the whole list shuffled within consecutive windows of
   `shuffle_buffer` samples. It does not depend on the world size or the number of workers.
2. Weights (optional, one per entry of `sources`). Without weights a source contributes exactly its size per
   epoch. With weights the epoch keeps its length N (the sum of all sizes) and source g contributes
   round(N * w_g / sum(w)) samples (largest remainder, so the parts add up to N): a source with a larger share
   than its size is repeated in further passes (each pass its own shuffle), a smaller share takes a prefix of
   its shuffled pass, a different subset each epoch. So a weight is the probability that a sample of the epoch
   comes from that source.
3. Ranks. Remainder policy: the global list is TRUNCATED to a multiple of world_size (at most world_size - 1
   samples dropped, the tail of that epoch's shuffled order, so a different few each epoch) and rank r takes the
   r-th contiguous block (contiguous so each rank reads about 1/world_size of the shards). Every rank gets exactly
   `len(stream)` samples. If there are fewer samples than ranks, every rank gets one sample, wrapping around
   (the only case where a sample repeats within an epoch), so no rank is ever left without work.
4. Workers. Within a rank, the list is cut into chunks of `batch_size` and chunk j goes to DataLoader worker
   j % num_workers, which is exactly the order in which DataLoader hands out the workers' batches: with
   `DataLoader(stream, batch_size=stream.batch_size, num_workers=W)` the rank sees the same sample order for any W.
   Workers are disjoint; a worker with no chunk just ends (the rank total is still exact).
5. Resume. `state_dict()` = (epoch, samples of the epoch this rank consumed); restoring it makes the next
   iteration start at that position of the rank's list, so nothing repeats and nothing is skipped. With DataLoader
   workers the stream object in the trainer cannot see what the workers yielded: pass the number of samples
   taken, `state_dict(taken=n)`.
6. Integrity. With `verify`, each shard's size is checked when it is read, and its bytes by sha256: member by
   member, when it is decoded, where the shard record lists `member_sha256` and the manifest vouches for that
   record (`index_sha256`, schema 1.1; each worker then hashes only what it decodes), else the whole shard when
   read. A bad shard, record or sample, or an undecodable sample, raises `ShardError` naming the shard (and the
   sample key). With `skip_corrupt` those samples are skipped and
   counted in `stream.skipped` (per process: each DataLoader worker counts its own); then this rank yields fewer
   than `len(stream)` samples, and under DDP the trainer must tolerate uneven ends (e.g. `Join`).
7. Read-ahead. While the members of one shard are decoded, a background thread reads (and, for shards without
   member digests, sha256-checks) the next shard this worker will need; file reads and hashlib release the GIL.
   A sample is only yielded once its bytes have passed their check.

A worker reads only the shards its positions need and keeps the last few (enough for a shuffle window) in memory.
With `persistent_workers=True` DataLoader workers keep their copy of the stream: call `set_epoch` before workers
start, i.e. do not combine persistent workers with epochs.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import torch
from smartpretrain.schema.codec import DecodeError, decode
from smartpretrain.schema.scenario import Scenario
from smartpretrain.schema.shards import ShardError, verify_shard_bytes
from smartpretrain.schema.versioning import SchemaVersionError
from torch.utils.data import IterableDataset, get_worker_info

from .source import Member, ShardSet, ShardSource

Loaded = tuple[bytes, list[Member], list[str] | None]  # a shard's bytes, members, member sha256s to check
_PASS, _PIECES, _WINDOWS = 0, 1, 2  # tags that keep the random streams of the planning steps apart


def _largest_remainder(total: int, weights: list[float]) -> list[int]:
    """Integer shares of `total` proportional to `weights`, adding up to `total` exactly."""
    s = float(sum(weights))
    if s <= 0 or any(w < 0 for w in weights):
        raise ValueError(f"weights must be >= 0 with a positive sum, got {weights}")
    exact = [total * w / s for w in weights]
    shares = [math.floor(x) for x in exact]
    for i in sorted(range(len(weights)), key=lambda i: (shares[i] - exact[i], i))[: total - sum(shares)]:
        shares[i] += 1
    return shares


def epoch_order(groups: list[list[tuple[int, int]]], *, seed: int, epoch: int, shuffle_buffer: int,
                weights: list[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The epoch's global order as (shard id, member index) arrays; a pure function of its arguments.

    `groups[g]` lists (global shard id, count) of source g. See the module docstring for the steps.
    """
    sizes = [sum(c for _, c in g) for g in groups]
    total = sum(sizes)
    targets = sizes if weights is None else _largest_remainder(total, weights)
    pieces: list[tuple[int, np.ndarray]] = []
    for g, (shards, target) in enumerate(zip(groups, targets)):
        left, passes = target, 0
        while left > 0 and sizes[g] > 0:
            rng = np.random.default_rng([_PASS, seed, epoch, g, passes])
            for i in rng.permutation(len(shards)):
                shard, count = shards[i]
                if count == 0 or left == 0:
                    continue
                members = rng.permutation(count)[:left]
                pieces.append((shard, members))
                left -= len(members)
            passes += 1
    rng = np.random.default_rng([_PIECES, seed, epoch])
    pieces = [pieces[i] for i in rng.permutation(len(pieces))]
    if not pieces:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    shard_ids = np.concatenate([np.full(len(m), s, np.int64) for s, m in pieces])
    member_ids = np.concatenate([m.astype(np.int64) for _, m in pieces])
    if shuffle_buffer > 1:
        rng = np.random.default_rng([_WINDOWS, seed, epoch])
        window = np.arange(len(shard_ids)) // shuffle_buffer
        perm = np.lexsort((rng.random(len(shard_ids)), window))
        shard_ids, member_ids = shard_ids[perm], member_ids[perm]
    return shard_ids, member_ids


def rank_positions(total: int, rank: int, world_size: int) -> np.ndarray:
    """Positions in the global order that rank `rank` takes (the remainder policy of the module docstring)."""
    if total == 0:
        return np.zeros(0, np.int64)
    per_rank = total // world_size if total >= world_size else 1
    return (rank * per_rank + np.arange(per_rank, dtype=np.int64)) % total


def worker_positions(count: int, start: int, batch_size: int, worker: int, num_workers: int) -> np.ndarray:
    """Indices into the rank's list, from `start` on, that `worker` yields: chunks of `batch_size`, round robin."""
    index = np.arange(start, count, dtype=np.int64)
    return index[((index - start) // batch_size) % num_workers == worker]


class ShardStream(IterableDataset):
    """Scenarios from all `sources` (folders, manifests, folders above manifests, URLs), mixed and DDP-split.

    `rank`/`world_size` default to torch.distributed's when it is initialised, else 0/1. `batch_size` must match
    the DataLoader's for the worker order to equal the rank order (it does not affect which samples a rank gets).
    """

    def __init__(self, sources: list[str], *, weights: list[float] | None = None, seed: int = 0,
                 shuffle_buffer: int = 64, skip_corrupt: bool = False, rank: int | None = None,
                 world_size: int | None = None, verify: bool = True, batch_size: int = 1) -> None:
        super().__init__()
        if isinstance(sources, str):
            sources = [sources]
        if not sources:
            raise ValueError("ShardStream needs at least one shard set")
        if weights is not None and len(weights) != len(sources):
            raise ValueError(f"{len(weights)} weights for {len(sources)} sources (one weight per source)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.sets: list[ShardSet] = []
        self.groups: list[list[tuple[int, int]]] = []
        self._shard_of: list[tuple[int, int]] = []  # global shard id -> (set index, shard index in its set)
        for source in sources:
            group = []
            for shard_set in ShardSource.resolve(source):
                for i, count in enumerate(shard_set.counts):
                    group.append((len(self._shard_of), count))
                    self._shard_of.append((len(self.sets), i))
                self.sets.append(shard_set)
            self.groups.append(group)
        self.weights = None if weights is None else [float(w) for w in weights]
        if self.weights is not None:
            _largest_remainder(1, self.weights)  # validate now, not in a worker
        self.seed, self.shuffle_buffer, self.batch_size = int(seed), int(shuffle_buffer), int(batch_size)
        self.skip_corrupt, self.verify = skip_corrupt, verify
        self._rank, self._world_size = rank, world_size
        self.epoch, self._start, self._taken = 0, 0, 0
        self.skipped = 0
        self.total = sum(c for g in self.groups for _, c in g)
        positive = [c for g in self.groups for _, c in g if c > 0]
        # Cache sizing only (a shard evicted too early is read again, never lost): the median shard size, not the
        # smallest, so one short last shard cannot make every worker hold dozens of ~40 MB shards.
        self._typical_count = int(np.median(positive)) if positive else 1

    # -- distributed layout -------------------------------------------------------------------------------
    @property
    def rank(self) -> int:
        if self._rank is not None:
            return self._rank
        dist = torch.distributed
        return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0

    @property
    def world_size(self) -> int:
        if self._world_size is not None:
            return self._world_size
        dist = torch.distributed
        return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1

    def __len__(self) -> int:
        """Samples per rank per epoch (the same on every rank; the epoch length does not change with weights)."""
        return len(rank_positions(self.total, self.rank, self.world_size))

    # -- epochs and resume --------------------------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        """Start epoch `epoch` from its beginning, unless it is the epoch a restored state is in the middle of."""
        if int(epoch) != self.epoch:
            self.epoch, self._start = int(epoch), 0
        self._taken = 0

    @property
    def start(self) -> int:
        """Position in this rank's list where the current epoch's iteration begins (> 0 only after a resume)."""
        return self._start

    def state_dict(self, taken: int | None = None) -> dict:
        """(epoch, samples of this epoch consumed by this rank). `taken`: samples the trainer took since this
        iteration began (needed with DataLoader workers; without workers the stream counts them itself)."""
        consumed = self._start + (self._taken if taken is None else int(taken))
        return {"epoch": self.epoch, "consumed": consumed, "seed": self.seed, "world_size": self.world_size}

    def load_state_dict(self, state: dict) -> None:
        if state.get("world_size", self.world_size) != self.world_size or state.get("seed", self.seed) != self.seed:
            raise ValueError(f"state was saved with seed {state.get('seed')} and world size {state.get('world_size')}"
                             f", this stream has seed {self.seed} and world size {self.world_size}")
        self.epoch, self._start, self._taken = int(state["epoch"]), int(state["consumed"]), 0

    # -- reading ------------------------------------------------------------------------------------------
    def positions(self, worker: int = 0, num_workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(shard ids, member indexes) this (rank, worker) yields in the current epoch from the current start."""
        shard_ids, member_ids = epoch_order(self.groups, seed=self.seed, epoch=self.epoch,
                                            shuffle_buffer=self.shuffle_buffer, weights=self.weights)
        mine = rank_positions(len(shard_ids), self.rank, self.world_size)
        mine = mine[worker_positions(len(mine), self._start, self.batch_size, worker, num_workers)]
        return shard_ids[mine], member_ids[mine]

    def key(self, shard_id: int, member: int) -> str:
        """The sample key at (global shard id, member), reading only the member index; for tests and tools."""
        set_index, shard = self._shard_of[shard_id]
        data = self.sets[set_index].read_shard(shard, self.verify)
        return self.sets[set_index].members(shard, data)[member][0]

    def __iter__(self) -> Iterator[Scenario]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        shard_ids, member_ids = self.positions(worker, num_workers)
        keep = math.ceil((self.shuffle_buffer + num_workers * self.batch_size) / self._typical_count) + 2
        cache: OrderedDict[int, Loaded | None] = OrderedDict()
        self._taken = 0
        read_ahead = _ReadAhead(self._load, shard_ids)
        try:
            for shard_id, member in zip(shard_ids.tolist(), member_ids.tolist()):
                if shard_id not in cache:
                    cache[shard_id] = read_ahead.load(shard_id)
                    while len(cache) > keep:
                        cache.popitem(last=False)
                else:
                    cache.move_to_end(shard_id)
                loaded = cache[shard_id]
                if loaded is None:  # a corrupt shard, skipped
                    self.skipped += 1
                    continue
                data, members, digests = loaded
                key, offset, size = members[member]
                blob = memoryview(data)[offset:offset + size]  # no 100 KB copy per sample
                try:
                    if digests is not None:
                        digest = hashlib.sha256(blob).hexdigest()
                        if digest != digests[member]:
                            raise DecodeError(f"sha256 {digest} does not match the shard record's {digests[member]}")
                    scenario = decode(blob)
                except (DecodeError, SchemaVersionError) as exc:
                    set_index, shard = self._shard_of[shard_id]
                    error = ShardError(f"{self.sets[set_index].location(shard)}: sample {key}: {exc}")
                    if not self.skip_corrupt:
                        raise error from exc
                    self.skipped += 1
                    continue
                self._taken += 1
                yield scenario
        finally:
            read_ahead.close()

    def _load(self, shard_id: int) -> Loaded | None:
        """(bytes, members, member sha256s to check or None). With a record the manifest vouches for, each member
        is checked when it is decoded instead of hashing the whole shard: a DataLoader worker decodes only its
        share of a shard's members (measured: with 2 workers each hashing every whole shard, 2 workers gave only
        1.15-1.4x one worker)."""
        set_index, shard = self._shard_of[shard_id]
        shard_set = self.sets[set_index]
        try:
            record = shard_set.record(shard, self.verify)
            per_member = self.verify and shard_set.vouched_digests(shard, record)
            data = shard_set.read_shard(shard, self.verify, whole_sha256=not per_member)
            members, digests = shard_set.member_index(shard, data, record)
            if per_member and digests is None:  # the record's offsets do not fit these bytes: check them whole
                verify_shard_bytes(shard_set.location(shard), data, shard_set.manifest["shards"][shard])
            return data, members, digests if self.verify else None
        except ShardError:
            if not self.skip_corrupt:
                raise
            return None


class _ReadAhead:
    """Loads shards in the order of their first use, one shard ahead, in a single background thread.

    `load(shard)` returns that shard's `Loaded` (or None) — from the thread when it was read ahead, else read now —
    and starts reading the next shard of the first-use order. Errors surface in `load`, in the caller's thread.
    """

    def __init__(self, load: Callable[[int], Loaded | None], shard_ids: np.ndarray) -> None:
        _, first = np.unique(shard_ids, return_index=True)
        self._order = shard_ids[np.sort(first)].tolist()
        self._next = {shard: self._order[i + 1] for i, shard in enumerate(self._order[:-1])}
        self._read = load
        self._pool: ThreadPoolExecutor | None = None
        self._pending: dict[int, Future] = {}
        self._requested: set[int] = set()  # each shard is read ahead at most once (a reload after eviction is not)

    def load(self, shard_id: int) -> Loaded | None:
        future = self._pending.pop(shard_id, None)
        upcoming = self._next.get(shard_id)
        if upcoming is not None and upcoming not in self._requested:
            self._requested.add(upcoming)
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-read-ahead")
            self._pending[upcoming] = self._pool.submit(self._read, upcoming)
        return self._read(shard_id) if future is None else future.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)  # an abandoned read ends on its own
            self._pool = None
        self._pending.clear()
