"""A torch IterableDataset of plain scenarios for other teams' jobs: split by sample, every scenario exactly once.

Plain webdataset splits shard sets by SHARD across DataLoader workers and ranks, so a one-shard set fails with two
workers ("fewer shards than workers") and a four-shard set gave 3 and 41 scenarios to two workers. This dataset
splits by SAMPLE (sample_split.py): over all (rank, worker) pairs every scenario of the sources is yielded exactly
once per epoch, the shares differing by at most one, for any number of shards, workers or ranks. Each consumer's
members of a shard are contiguous, so it fetches them with one range read (HTTP Range, object-store range, local
read) and checks each against the shard record's `member_sha256`, the record against the manifest's
`index_sha256`; sets without per-member digests are read and checked whole. While one shard is decoded the next is
read and its members checked in a background thread (read_ahead.py), and DataLoader workers hand scenarios over
through shared memory (worker_transport.py), as ShardStream's do. Arrays are writable, so
torch takes them without a copy or a "not writable" warning; `collate_scenarios` (pad_collate.py) batches them.

Unlike ShardStream (the pre-training stream: equal counts per rank, resumable, weighted mixing), ranks here may
get one sample more or less than each other: a DDP training loop over this dataset must tolerate uneven ends
(e.g. `torch.distributed.algorithms.Join`), or use ShardStream.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from smartpretrain.schema.codec import DecodeError, decode
from smartpretrain.schema.distinct_sets import resolve_distinct
from smartpretrain.schema.mixing import warn_if_mixed
from smartpretrain.schema.scenario import Scenario
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.schema.shardset import LoadedShard
from smartpretrain.schema.storage import is_url
from smartpretrain.schema.storage.cache import ShardCache, cached, settle
from smartpretrain.schema.versioning import SchemaVersionError
from smartpretrain.train.data import worker_transport
from smartpretrain.train.data.cache_fill import cache_fill
from smartpretrain.train.data.read_ahead import ReadAhead
from smartpretrain.train.data.sample_split import consumer_positions
from smartpretrain.train.data.verified import VerifiedMembers, file_identity, first_positions, local_file, read_tag
from torch.utils.data import IterableDataset, get_worker_info


def _layout(explicit: int | None, env: str, from_dist: Callable[[], int], default: int) -> int:
    """rank or world size: given, else torch.distributed's when initialised, else the launcher's env var."""
    if explicit is not None:
        return int(explicit)
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return from_dist()
    return int(os.environ.get(env, default))


class ScenarioDataset(IterableDataset):
    """Scenarios of all `sources` (shard-set folders, manifests, folders above them, http(s)/s3/gs URLs).

    `rank` / `world_size`: given, else torch.distributed's, else the env vars RANK / WORLD_SIZE, else 0 / 1.
    `shuffle`: a seeded order per epoch (`set_epoch`): shards permuted, then each consumer's block permuted within
    windows of `shuffle_buffer` samples. `skip_corrupt`: a sample or shard that fails its check or does not decode
    is skipped and counted in `skipped` (per process) instead of raising ShardError. `transform` maps each
    Scenario before it is yielded (in the worker). `cache_dir` / `cache_limit` (bytes, or "20GB"): keep remote
    shards on local disk, shared by the machine's processes (schema/storage/cache.py); each is then fetched whole
    once instead of by range reads.
    """

    def __init__(self, sources: str | list[str], *, shuffle: bool = False, seed: int = 0, shuffle_buffer: int = 256,
                 rank: int | None = None, world_size: int | None = None, verify: bool = True,
                 skip_corrupt: bool = False, transform: Callable[[Scenario], Any] | None = None,
                 cache_dir: str | Path | None = None, cache_limit: int | str | None = None) -> None:
        super().__init__()
        sources = [sources] if isinstance(sources, str) else list(sources)
        if not sources:
            raise ValueError("ScenarioDataset needs at least one shard set")
        cache = ShardCache(cache_dir, cache_limit) if cache_dir is not None else None
        self.sets = [cached(shard_set, cache) for found in resolve_distinct(sources) for shard_set in found]
        warn_if_mixed(self.sets)
        self._shards = [(s, i) for s, shard_set in enumerate(self.sets) for i in range(len(shard_set.entries))]
        self.counts = [self.sets[s].counts[i] for s, i in self._shards]
        self._first = first_positions(self.counts)
        self._verified = VerifiedMembers(sum(self.counts))  # shared with the workers (verified.py)
        self.shuffle, self.seed, self.shuffle_buffer = shuffle, int(seed), int(shuffle_buffer)
        self.verify, self.skip_corrupt, self.transform = verify, skip_corrupt, transform
        self.rank = _layout(rank, "RANK", lambda: torch.distributed.get_rank(), 0)
        self.world_size = _layout(world_size, "WORLD_SIZE", lambda: torch.distributed.get_world_size(), 1)
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} is not in a world of {self.world_size}")
        self.epoch = 0
        self.skipped = 0

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose order the next iteration follows (only matters with `shuffle`)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        """Scenarios this rank yields per epoch over all its workers (ranks differ by at most one)."""
        return len(self.positions(0, 1)[0])

    def positions(self, worker: int = 0, num_workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(shard ids, member indexes) that (this rank, `worker`) reads this epoch; shard ids index `self.counts`."""
        return consumer_positions(self.counts, self.rank, self.world_size, worker, num_workers, shuffle=self.shuffle,
                                  seed=self.seed, epoch=self.epoch, shuffle_buffer=self.shuffle_buffer)

    def location(self, shard_id: int) -> str:
        set_index, shard = self._shards[shard_id]
        return self.sets[set_index].location(shard)

    def __iter__(self) -> Iterator[Any]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        if info is not None:
            worker_transport.install()  # scenarios to the main process through shared memory, not the pipe
        shard_ids, members = self.positions(worker, num_workers)
        spans = self._spans(shard_ids, members)
        # Writable arrays are what the caller gets. A worker's scenario reaches it as a copy (shared memory or
        # pickle: owned, writable), so a worker decodes read-only views, one copy fewer, unless a transform of
        # the caller's may write to them first.
        writable = info is None or self.transform is not None
        mine: dict[int, list[int]] = {}
        for shard_id, member in zip(shard_ids.tolist(), members.tolist()):
            mine.setdefault(shard_id, []).append(member)
        # Loaded spans kept while their members may still come (a shuffle window spans a few shards).
        keep = 2 + self.shuffle_buffer // max(1, min((c for c in self.counts if c), default=1)) if self.shuffle else 1
        cache: OrderedDict[int, tuple[LoadedShard | None, int]] = OrderedDict()
        # As ShardStream: read ahead where it overlaps something (one worker, or remote shards).
        ahead = num_workers <= 1 or any(is_url(shard_set.root) for shard_set in self.sets)
        read_ahead = ReadAhead(lambda shard_id: self._load(shard_id, *spans[shard_id]),
                               lambda shard_id, result, stop: self._check_ahead(shard_id, result, spans[shard_id],
                                                                                mine[shard_id], stop),
                               shard_ids if ahead else shard_ids[:0], cache_fill(self.sets, self._shards, shard_ids))
        try:
            for shard_id, member in zip(shard_ids.tolist(), members.tolist()):
                first, stop = spans[shard_id]
                if shard_id not in cache:
                    cache[shard_id] = read_ahead.load(shard_id)
                    while len(cache) > keep:
                        cache.popitem(last=False)
                loaded, tag = cache[shard_id]
                if loaded is None:  # a shard that could not be read or checked, skipped
                    self.skipped += 1
                    continue
                try:
                    blob = self._verified.blob(loaded, self._first[shard_id] + member, member - first, tag)
                    scenario = decode(blob, writable=writable)
                except (DecodeError, SchemaVersionError) as exc:
                    error = ShardError(f"{loaded.where}: sample {loaded.members[member - first][0]}: {exc}")
                    if not self.skip_corrupt:
                        raise error from exc
                    self.skipped += 1
                    continue
                yield scenario if self.transform is None else self.transform(scenario)
        finally:
            read_ahead.close()
            settle(self.sets)

    @staticmethod
    def _spans(shard_ids: np.ndarray, members: np.ndarray) -> dict[int, tuple[int, int]]:
        """shard id -> [first, stop) of the members this consumer reads there (contiguous by construction)."""
        spans: dict[int, tuple[int, int]] = {}
        for shard_id in np.unique(shard_ids).tolist():
            mine = members[shard_ids == shard_id]
            spans[shard_id] = (int(mine.min()), int(mine.max()) + 1)
        return spans

    def _load(self, shard_id: int, first: int, stop: int) -> tuple[LoadedShard | None, int]:
        """(members first..stop-1 of a shard, the identity tag of its file: verified.py). A shard on local disk (or
        in the cache) is mapped and its members taken from the map (no copy); a remote one is range-read."""
        set_index, shard = self._shards[shard_id]
        shard_set = self.sets[set_index]
        path = local_file(shard_set, shard)
        before = file_identity(path)
        try:
            if path is None:
                return shard_set.load_span(shard, first, stop, self.verify), 0
            whole = shard_set.load(shard, self.verify)
        except ShardError:
            if not self.skip_corrupt:
                raise
            return None, 0
        span = LoadedShard(whole.where, whole.data, whole.members[first:stop],
                           None if whole.digests is None else whole.digests[first:stop])
        tag, checked_whole = read_tag(shard_set, shard, path, before)
        if checked_whole and whole.digests is not None:
            self._verified.record_all(self._first[shard_id], len(whole.members), tag)
        return span, tag

    def _check_ahead(self, shard_id: int, result: tuple[LoadedShard | None, int], span: tuple[int, int],
                     members: list[int], stop: threading.Event) -> None:
        """In a read-ahead thread: check this worker's `members` of a loaded span (verified.py)."""
        loaded, tag = result
        if loaded is not None:  # the span's member 0 is the shard's member span[0]
            self._verified.check_ahead(loaded, self._first[shard_id] + span[0], [m - span[0] for m in members], tag,
                                       stop)
