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
    assert 0 in checked and 2 not in checked  # a shard read ahead (1's may not have started before the close);
    # the first is checked by its decoder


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


def test_a_shard_is_handed_over_once_read_while_its_check_goes_on() -> None:
    """The decoder does not wait for the thread's check (verified.py: they check from opposite ends)."""
    release, in_check = threading.Event(), threading.Event()

    def slow_check(shard: int, result: object, stop: threading.Event) -> None:
        in_check.set()
        release.wait(10)

    ahead = ReadAhead(lambda shard: shard, slow_check, np.array([0, 1]))
    try:
        ahead.load(0)
        assert in_check.wait(5)
        began = time.perf_counter()
        assert ahead.load(1) == 1
        assert time.perf_counter() - began < 2, "the decoder waited for the check"
    finally:
        release.set()
        ahead.close()


def test_the_thread_checks_the_members_last_first() -> None:
    from smartpretrain.train.data.verified import VerifiedMembers

    order: list[int] = []

    class Loaded:
        digests = ["x"] * 5

        def blob(self, member: int) -> bytes:
            order.append(member)
            return b""

    VerifiedMembers(10).check_ahead(Loaded(), 5, [0, 1, 2, 3, 4], tag=7)
    assert order == [4, 3, 2, 1, 0]


def test_a_member_the_other_thread_is_hashing_is_left_to_it() -> None:
    from smartpretrain.train.data.verified import VerifiedMembers

    order: list[int] = []

    class Loaded:
        digests = ["x"] * 4
        members = [("key", 0, 1)] * 4
        data = b"abcd"

        def blob(self, member: int) -> memoryview:
            order.append(member)
            return memoryview(self.data)[:1]

    verified = VerifiedMembers(4)
    verified._tags[1] = -7  # the decoder is hashing member 1 now
    verified.check_ahead(Loaded(), 0, [0, 1, 2], tag=7)
    assert order == [2, 0]
    verified._tags[3] = -7  # the thread is hashing member 3: the decoder waits for its verdict
    threading.Timer(0.2, lambda: verified._tags.__setitem__(3, 7)).start()
    assert bytes(verified.blob(Loaded(), 3, 3, 7)) == b"a" and order == [2, 0]
    verified._tags[0] = -7  # a claim left by a dead process: hashed after the wait, not waited on forever
    assert bytes(verified.blob(Loaded(), 0, 0, 7)) == b"a" and order == [2, 0, 0] and verified._tags[0] == 7
