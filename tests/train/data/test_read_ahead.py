"""ReadAhead (train/data/read_ahead.py): shards come back in the caller's thread as if read there, each read once,
and `close` leaves no thread working on a shard (a file rewritten after the loop, while a thread still hashed its
memory map, would be a bus error that kills the process)."""

from __future__ import annotations

import threading
import time

import numpy as np
from smartpretrain.train.data.read_ahead import ReadAhead


def test_each_shard_is_read_once_and_returned_where_it_is_asked_for() -> None:
    reads: list[tuple[int, str]] = []
    checked: list[int] = []

    def load(shard: int) -> str:
        reads.append((shard, threading.current_thread().name))
        return f"shard {shard}"

    ahead = ReadAhead(load, lambda shard, result, stop: checked.append(shard), np.array([2, 2, 0, 0, 1, 2]))
    try:
        assert [ahead.load(s) for s in (2, 0, 1)] == ["shard 2", "shard 0", "shard 1"]
    finally:
        ahead.close()
    assert sorted(s for s, _ in reads) == [0, 1, 2]  # once each
    where = dict(reads)
    assert where[2] == threading.current_thread().name  # the first, read where it is asked for; the others ahead
    assert where[0].startswith("shard-read-ahead") and where[1].startswith("shard-read-ahead")
    assert sorted(checked) == [0, 1]  # the shards read ahead; the first is checked by its decoder


def test_close_stops_the_checks_and_waits_for_them() -> None:
    started, state = threading.Event(), {"in_check": False}

    def slow_check(shard: int, result: object, stop: threading.Event) -> None:
        state["in_check"] = True
        started.set()
        for _ in range(200):  # a shard's members, one by one, until told to stop
            if stop.is_set():
                break
            time.sleep(0.01)
        state["in_check"] = False

    ahead = ReadAhead(lambda shard: shard, slow_check, np.array([0, 1]))
    ahead.load(0)  # read now; shard 1 is read ahead and its members checked in the thread
    assert started.wait(5)
    began = time.perf_counter()
    ahead.close()
    assert not state["in_check"], "close returned while a thread still worked on a shard"
    assert time.perf_counter() - began < 1.5, "close waited for the whole check instead of stopping it"
    assert not [t for t in threading.enumerate() if t.name.startswith("shard-read-ahead")]


def test_no_threads_without_shards() -> None:
    before = threading.active_count()
    ahead = ReadAhead(lambda shard: shard, lambda shard, result, stop: None, np.array([], dtype=np.int64))
    assert ahead.load(3) == 3  # a reader that reads ahead nothing still reads
    assert threading.active_count() == before
    ahead.close()
