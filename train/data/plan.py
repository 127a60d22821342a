"""The epoch plan of a ShardStream: which sample every (rank, worker) reads, in which order, as pure functions.

Everything here is a function of its arguments alone (seed, epoch, the manifests' counts, rank, world size,
workers) and reads no shard: every rank can plan its epoch before any byte is read, and any number of ranks or
workers, or a resume, gives the same global order.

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
   Elastic resume. What an epoch has consumed so far is a set of positions of its global order (`done`, kept as
   sorted [start, stop) intervals); a layout splits what is LEFT of the order, in global order, by the same
   policy: rank r of M takes the r-th contiguous block of len(left) // M positions. With nothing done this is the
   split above. Ranks that stopped after c_r samples each add their blocks' first c_r positions to `done`
   (`consumed_intervals`), whatever their number, so a run resumed on another world size (or worker count)
   continues the same global order: no position is taken twice in an epoch, and at the epoch's end at most M - 1
   positions are left out, M being the world size of its last part (the tail of what was left; none when the
   count divides). Resumed on the same world size, every rank's list is exactly its uninterrupted one's rest.
4. Workers. Within a rank, the list is cut into chunks of `batch_size` and chunk j goes to DataLoader worker
   j % num_workers, which is exactly the order in which DataLoader hands out the workers' batches: with
   `DataLoader(stream, batch_size=stream.batch_size, num_workers=W)` the rank sees the same sample order for any W.
   Workers are disjoint; a worker with no chunk just ends (the rank total is still exact).
"""

from __future__ import annotations

import math

import numpy as np

_PASS, _PIECES, _WINDOWS = 0, 1, 2  # tags that keep the random streams of the planning steps apart


def largest_remainder(total: int, weights: list[float]) -> list[int]:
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
    targets = sizes if weights is None else largest_remainder(total, weights)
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


def rank_positions(total: int, rank: int, world_size: int, done: list[list[int]] | None = None) -> np.ndarray:
    """Positions in the global order that rank `rank` takes, of those not `done` yet (the remainder policy of the
    module docstring)."""
    left = left_positions(total, done or [])
    if len(left) == 0:
        return left
    if total < world_size:  # an epoch smaller than the world: one each, wrapping around
        return left[[rank % len(left)]]
    per_rank = len(left) // world_size
    return left[rank * per_rank:(rank + 1) * per_rank]


def left_positions(total: int, done: list[list[int]]) -> np.ndarray:
    """Positions 0..total-1 of the global order that are in none of the [start, stop) intervals `done`."""
    keep = np.ones(total, dtype=bool)
    for start, stop in done:
        keep[max(0, int(start)):min(total, int(stop))] = False
    return np.flatnonzero(keep).astype(np.int64)


def as_intervals(positions: np.ndarray) -> list[list[int]]:
    """Positions (any order, repeats allowed) as sorted, disjoint, non-adjacent [start, stop) intervals."""
    unique = np.unique(np.asarray(positions, dtype=np.int64))
    if len(unique) == 0:
        return []
    breaks = np.flatnonzero(np.diff(unique) != 1) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [len(unique)]])
    return [[int(unique[a]), int(unique[b - 1]) + 1] for a, b in zip(starts.tolist(), stops.tolist())]


def consumed_intervals(total: int, done: list[list[int]], consumed: list[int]) -> list[list[int]]:
    """`done` plus what each rank of a layout (rank r stopped after `consumed[r]` samples of its list, the list
    computed from `done`) took: the epoch's positions consumed so far, as intervals."""
    world_size = len(consumed)
    taken = [np.arange(a, b, dtype=np.int64) for a, b in done]
    for rank, count in enumerate(consumed):
        mine = rank_positions(total, rank, world_size, done)
        if not 0 <= count <= len(mine):
            raise ValueError(f"rank {rank} of {world_size} consumed {count} samples of its {len(mine)}")
        taken.append(mine[:count])
    return as_intervals(np.concatenate(taken) if taken else np.zeros(0, np.int64))


def worker_positions(count: int, start: int, batch_size: int, worker: int, num_workers: int) -> np.ndarray:
    """Indices into the rank's list, from `start` on, that `worker` yields: chunks of `batch_size`, round robin."""
    index = np.arange(start, count, dtype=np.int64)
    return index[((index - start) // batch_size) % num_workers == worker]
