"""Members are hashed once per file, not once per epoch (train/data/verified.py), and a changed file is checked
again: a byte flipped after the first epoch is caught in the second, even with its mtime set back."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from smartpretrain.schema import shardset
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.train.data.scenarios import ScenarioDataset
from smartpretrain.train.data.stream import ShardStream
from synthetic_shards import write_synthetic_set
from torch.utils.data import DataLoader


def _count_checks(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    check = shardset.member_digest_mismatch

    def counting(blob, expected):
        calls[0] += 1
        return check(blob, expected)

    monkeypatch.setattr(shardset, "member_digest_mismatch", counting)
    return calls


@pytest.mark.parametrize("reader", ["stream", "dataset"])
def test_each_member_is_hashed_once_per_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reader: str) -> None:
    write_synthetic_set(tmp_path / "s", 40, 8)
    calls = _count_checks(monkeypatch)
    data = ShardStream([str(tmp_path / "s")]) if reader == "stream" else ScenarioDataset(str(tmp_path / "s"))
    for epoch in range(3):
        data.set_epoch(epoch)
        assert len(list(data)) == 40
        assert calls[0] == 40, f"epoch {epoch}: {calls[0]} member checks"  # all in epoch 0, none after


@pytest.mark.parametrize("reader", ["stream", "dataset"])
@pytest.mark.parametrize("keep_mtime", [False, True])
def test_a_shard_changed_after_an_epoch_is_checked_again(tmp_path: Path, reader: str, keep_mtime: bool) -> None:
    write_synthetic_set(tmp_path / "s", 40, 8)
    data = ShardStream([str(tmp_path / "s")], batch_size=4) if reader == "stream" else \
        ScenarioDataset(str(tmp_path / "s"))
    loader = DataLoader(data, batch_size=4, num_workers=2, collate_fn=list)
    assert sum(len(b) for b in loader) == 40
    shard = tmp_path / "s" / "shard-000002.tar"
    before = shard.stat()
    blob = bytearray(shard.read_bytes())
    blob[len(blob) // 2] ^= 0x01  # inside a member (the shard is members nearly end to end)
    with open(shard, "r+b") as f:  # in place: same inode and size
        f.write(bytes(blob))
    if keep_mtime:
        os.utime(shard, ns=(before.st_atime_ns, before.st_mtime_ns))
    data.set_epoch(1)
    with pytest.raises(ShardError, match=r"shard-000002.tar: sample .*sha256"):
        list(data)


@pytest.mark.parametrize("reader", ["stream", "dataset"])
def test_a_cache_entry_this_process_fetched_is_not_hashed_member_by_member(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch,
                                                                            reader: str) -> None:
    """The cache hashed the download whole on its way in; a process that did not write the entry (here: a fresh
    reader, whose cache object wrote nothing) checks every member it takes, once; an entry changed in place after
    it was written is checked again."""
    from logged_server import logged_server

    write_synthetic_set(tmp_path / "www" / "s", 40, 8)
    calls = _count_checks(monkeypatch)

    def make(url: str):
        return ShardStream([url], cache_dir=tmp_path / "cache") if reader == "stream" else \
            ScenarioDataset(url, cache_dir=tmp_path / "cache")

    with logged_server(tmp_path / "www") as (url, _):
        fetching = make(url + "s/")
        assert len(list(fetching)) == 40 and calls[0] == 0  # fetched, hashed whole as written: no member check
        calls[0] = 0
        second = make(url + "s/")  # did not write the entries: each member checked once
        assert len(list(second)) == 40 and calls[0] == 40
        entry = next(p for p in (tmp_path / "cache" / "objects").glob("*/*") if not p.name.startswith("."))
        with open(entry, "r+b") as f:  # rewritten in place with the same bytes: the identity changes
            f.write(entry.read_bytes())
        calls[0] = 0
        fetching.set_epoch(1)
        assert len(list(fetching)) == 40 and calls[0] == 8  # that shard's members, checked again
