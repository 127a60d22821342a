"""Fetching a remote set's shards into the local cache well ahead of the reader, several at once.

ReadAhead (read_ahead.py) reads one shard ahead. Over a network with a local cache that left the first epoch
slower than LitData's, which downloads many chunks ahead at once, for two reasons: a download competes with the
decoding thread for the GIL (schema/storage/http_body.py), and an object store answers each request after a
latency that one request at a time cannot hide. So while a reader with a cache decodes, `CacheFill` keeps up to
`budget` bytes of the shards it will read next fetched or being fetched into the cache, `threads` at a time; at
the start of an epoch they mostly arrive while the reader still waits for its first shard. The reader then finds
them in the cache and only maps them (`bench/cache_download.py` measures the cold epoch without and with it). A
fill that fails is forgotten: the reader fetches that shard itself and reports its error as it would have.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np
from smartpretrain.schema.storage.cache import CachedStorage, parse_size

if TYPE_CHECKING:
    from smartpretrain.schema.shardset import ShardSet

FILL_AHEAD_ENV = "SP_CACHE_FILL_AHEAD"  # bytes (or "2GB") kept fetched ahead of a reader; 0: no fill
DEFAULT_FILL_AHEAD = 2 * 10**9
FILL_THREADS = 4


def fill_budget(cache_limit: int | None) -> int:
    """Bytes a reader keeps fetched ahead: SP_CACHE_FILL_AHEAD (default 2 GB), at most half the cache's limit, so
    what was fetched ahead is not evicted by what is fetched after it."""
    budget = parse_size(os.environ.get(FILL_AHEAD_ENV, "").strip() or DEFAULT_FILL_AHEAD) or 0
    return budget if cache_limit is None else min(budget, cache_limit // 2)


class CacheFill:
    """Fetches shards of `order` (first-use order, no repeats) with `fetch(shard)` ahead of the reader, keeping the
    bytes (`sizes[shard]`) from the reader's shard on to the last one submitted within `budget`."""

    def __init__(self, fetch: Callable[[int], None], order: list[int], sizes: dict[int, int], budget: int,
                 threads: int = FILL_THREADS) -> None:
        self._fetch, self._order, self._sizes, self._budget = fetch, order, sizes, budget
        self._index = {shard: i for i, shard in enumerate(order)}
        self._submitted = 0  # order[:_submitted] handed to the pool
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="shard-cache-fill")

    def reached(self, shard: int) -> None:
        """The reader now reads `shard`: submit the shards after it while they fit within the budget."""
        at = self._index.get(shard)
        if at is None or self._pool is None:
            return
        self._submitted = max(self._submitted, at + 1)  # the reader reads its own shard
        ahead = sum(self._sizes.get(s, 0) for s in self._order[at + 1:self._submitted])
        while self._submitted < len(self._order):
            size = self._sizes.get(self._order[self._submitted], 0)
            if ahead + size > self._budget:
                break
            self._pool.submit(self._quiet_fetch, self._order[self._submitted])
            ahead += size
            self._submitted += 1

    def _quiet_fetch(self, shard: int) -> None:
        with contextlib.suppress(Exception):  # the reader fetches it itself and says what went wrong
            self._fetch(shard)

    def close(self, wait: bool = False) -> None:
        """Drop the fills not started, those under way finishing in the background (into the cache, for later);
        with `wait`, finish every fill submitted before returning."""
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=not wait)
            self._pool = None


def cache_fill(sets: list[ShardSet], shards: list[tuple[int, int]], shard_ids: np.ndarray) -> CacheFill | None:
    """A CacheFill for the shards of `shard_ids` (a reader's positions, indexing `shards`: (set, shard) pairs)
    that are read through a local cache; None when none is (local sets, no cache) or the budget is 0."""
    _, first = np.unique(shard_ids, return_index=True)
    order = [int(s) for s in shard_ids[np.sort(first)].tolist()
             if isinstance(sets[shards[int(s)][0]].storage, CachedStorage)]
    if not order:
        return None
    storage = sets[shards[order[0]][0]].storage
    budget = fill_budget(storage.cache.limit)
    if budget <= 0:
        return None

    def fetch(shard_id: int) -> None:
        set_index, shard = shards[shard_id]
        sets[set_index].storage.fill(sets[set_index].location(shard))

    sizes = {s: int(sets[shards[s][0]].entries[shards[s][1]]["bytes"]) for s in order}
    return CacheFill(fetch, order, sizes, budget)
