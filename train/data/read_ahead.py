"""Reading the next shard while the current one is decoded, and checking members before the decoder reaches them.

A reader (ShardStream, ScenarioDataset) decodes one shard at a time. Reading the next one (a download, a cache fill,
a map) and hashing the members it will take from it (verified.py) leave the decoding thread for one background
thread; hashlib, file reads and socket reads release the GIL, so this overlaps on a second core. A shard is handed
to the decoder as soon as it is read, even when its check is not over: the thread checks its members from the last
one the decoder will take backwards, the decoder checks those not yet recorded as it goes forwards, and each leaves
a member the other is hashing to it (verified.py), so none is hashed twice. (The decoder once waited for the whole
check, a visible share of a first local epoch: bench/stream_peers.py. The first shard, read
where it is first asked for, is checked by the decoder alone: a thread checking it from the front at the same time
hashed the same members twice.) Nothing here decides what is trusted: a member the thread has not recorded is
checked by the decoder itself (verified.py), and errors surface in `load`, in the caller's thread.

`close` stops the thread's check between two members and waits for it: no background thread touches a shard's
memory map once its reader is done (a file rewritten after the loop, while a thread still hashed its map, would be
a bus error, not an exception).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
from smartpretrain.train.data.cache_fill import CacheFill


class ReadAhead:
    """Loads shards in the order of their first use, one shard ahead, in a background thread.

    `load(shard)` returns `load_now(shard)`'s result, read ahead in the thread when it was (then also handed to
    `check(shard, result, stop)` there, after the read, which checks the members to come, last first, until the
    event `stop` is set), else read now. It also starts reading the next shard of the first-use order. `shard_ids`
    empty: no thread at all.
    """

    def __init__(self, load_now: Callable[[int], Any], check: Callable[[int, Any, threading.Event], None],
                 shard_ids: np.ndarray, fill: CacheFill | None = None) -> None:
        _, first = np.unique(shard_ids, return_index=True)
        self._order = shard_ids[np.sort(first)].tolist()
        self._next = {shard: self._order[i + 1] for i, shard in enumerate(self._order[:-1])}
        self._read, self._check, self._fill = load_now, check, fill
        self._stop = threading.Event()
        self._pool: ThreadPoolExecutor | None = None
        self._pending: dict[int, Future] = {}
        self._requested: set[int] = set()  # each shard is read ahead at most once (a reload after eviction is not)

    def load(self, shard_id: int) -> Any:
        if self._fill is not None:
            self._fill.reached(shard_id)
        future = self._pending.pop(shard_id, None)
        upcoming = self._next.get(shard_id)
        if upcoming is not None and upcoming not in self._requested:
            self._requested.add(upcoming)
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-read-ahead")
            read = self._pool.submit(self._read, upcoming)
            self._pending[upcoming] = read
            self._pool.submit(self._check_once_read, upcoming, read)  # one thread: after the read, in order
        return self._read(shard_id) if future is None else future.result()

    def _check_once_read(self, shard_id: int, read: Future) -> None:
        if self._stop.is_set() or read.exception() is not None:  # a failed read is the reader's to report
            return
        self._check(shard_id, read.result(), self._stop)

    def close(self) -> None:
        """Stop the check at the next member and wait for the thread (a read in progress ends first)."""
        self._stop.set()
        if self._fill is not None:
            self._fill.close()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._pending.clear()
