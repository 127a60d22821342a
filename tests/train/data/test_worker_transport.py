"""Scenarios from DataLoader workers through shared memory (train/data/worker_transport.py): what the main process
gets equals what the worker sent, field by field, in arrays it owns; a ring never overwrites a scenario the main
process has not taken (a full ring pickles the default way); no shared-memory file outlives a loop."""

from __future__ import annotations

import dataclasses
import os
import pickle
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

import numpy as np
import pytest
from smartpretrain.schema.scenario import ARRAY_FIELDS
from smartpretrain.train.data import worker_transport
from smartpretrain.train.data.scenarios import ScenarioDataset
from smartpretrain.train.data.stream import ShardStream
from synthetic_shards import synthetic_scenario, write_synthetic_set
from torch.utils.data import DataLoader


def _same(a, b) -> bool:
    for name in ARRAY_FIELDS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            return False
    return a.meta() == b.meta() and list(a.track_id) == list(b.track_id)


def _via_ring(message: bytes) -> bool:
    return b"_rebuild" in bytes(message)


def _ours() -> set[str]:
    return {name for name in os.listdir(worker_transport.SHM_FOLDER) if name.startswith("smartpretrain-")}


@pytest.mark.skipif(not os.path.isdir(worker_transport.SHM_FOLDER), reason="no /dev/shm on this system")
@pytest.mark.parametrize("reader", ["stream", "dataset"])
def test_two_workers_deliver_the_same_scenarios_in_owned_arrays(tmp_path: Path, reader: str) -> None:
    write_synthetic_set(tmp_path / "s", 40, 8)
    data = ShardStream([str(tmp_path / "s")], batch_size=4) if reader == "stream" else \
        ScenarioDataset(str(tmp_path / "s"))
    reference = {s.scenario_id: s for s in (ShardStream([str(tmp_path / "s")]) if reader == "stream" else
                                            ScenarioDataset(str(tmp_path / "s")))}
    before = _ours()
    worker_transport._attached.clear()
    got = [s for batch in DataLoader(data, batch_size=4, num_workers=2, collate_fn=list) for s in batch]
    assert len(worker_transport._attached) == 2, "the scenarios did not come through the workers' rings"
    assert sorted(s.scenario_id for s in got) == sorted(reference)
    assert all(_same(s, reference[s.scenario_id]) for s in got)
    assert all(s.position.flags.writeable and s.position.flags.owndata is False for s in got)
    assert _ours() <= before, "a ring's file outlived the loop"


def test_a_full_ring_pickles_the_default_way_and_never_overwrites(monkeypatch: pytest.MonkeyPatch) -> None:
    base = synthetic_scenario(0)  # equal sizes, different contents: an overwrite would show
    scenarios = [dataclasses.replace(base, scenario_id=f"s{i}", position=base.position + i) for i in range(12)]
    one = max(sum(-(-getattr(s, n).nbytes // 64) * 64 for n in ARRAY_FIELDS) for s in scenarios)
    monkeypatch.setattr(worker_transport, "RING_BYTES", 3 * one + one // 2)  # room for three, then it wraps
    monkeypatch.setattr(worker_transport, "_ring", None)
    monkeypatch.setattr(ForkingPickler, "_extra_reducers", dict(ForkingPickler._extra_reducers))
    assert worker_transport.install()
    ring = worker_transport._ring
    try:
        sent = [ForkingPickler.dumps(s) for s in scenarios[:5]]  # nothing taken yet: two do not fit
        assert [_via_ring(b) for b in sent] == [True, True, True, False, False]
        taken = [pickle.loads(b) for b in sent]  # in order, as the main process takes them
        assert all(_same(a, b) for a, b in zip(taken, scenarios[:5]))
        for first in range(5, 12):  # the ring wraps; each message taken before the next is sent
            message = ForkingPickler.dumps(scenarios[first])
            assert _via_ring(message), f"scenario {first}: the ring had room but was not used"
            assert _same(pickle.loads(message), scenarios[first])
        late = [ForkingPickler.dumps(s) for s in scenarios[:4]]  # sent ahead of the main process again
        # the last one taken is released only when the next is taken: two or three fit, never four
        assert [_via_ring(b) for b in late] in ([True, True, False, False], [True, True, True, False])
        assert all(_same(pickle.loads(b), s) for b, s in zip(late, scenarios[:4]))
    finally:
        os.unlink(ring.path) if os.path.exists(ring.path) else None
        for attached in worker_transport._attached.values():
            attached.close()
        worker_transport._attached.clear()


@pytest.mark.skipif(not os.path.isdir(worker_transport.SHM_FOLDER), reason="no /dev/shm on this system")
def test_a_shared_memory_too_small_for_the_ring_falls_back_and_leaves_no_file(monkeypatch: pytest.MonkeyPatch) -> None:
    """A container's default /dev/shm is 64 MB: the ring's space is reserved up front, so a /dev/shm without room
    is an error at install (scenarios pickled the default way), never a SIGBUS at a later write."""
    def no_room(fd: int, offset: int, length: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", no_room)
    monkeypatch.setattr(worker_transport, "_ring", None)
    monkeypatch.setattr(ForkingPickler, "_extra_reducers", dict(ForkingPickler._extra_reducers))
    before = _ours()
    assert not worker_transport.install()
    assert worker_transport._ring is None and _ours() == before
    assert not _via_ring(ForkingPickler.dumps(synthetic_scenario(0)))
