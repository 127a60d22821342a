"""The local cache of remote shard sets (schema/storage/cache.py), against a real HTTP server whose request log
shows what was fetched: verified entries, one fetch per machine, least-recently-used eviction that spares files in
use, nothing half-written taken for an entry."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import threading
import time
from pathlib import Path

import pytest
from logged_server import logged_server
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.schema.storage.cache import CacheError, ShardCache, cached, parse_size
from synthetic_shards import write_synthetic_set


@pytest.fixture
def served(tmp_path: Path):
    root = tmp_path / "www"
    ids = write_synthetic_set(root / "synthetic" / "train", 24, 6)
    with logged_server(root) as (url, log):
        yield root, url + "synthetic/train/", log, ids


def manifest(root: Path) -> dict:
    return json.loads((root / "synthetic" / "train" / "manifest.json").read_text())


def test_parse_size() -> None:
    assert parse_size("20GB") == 20 * 10**9 and parse_size("512MiB") == 512 * 2**20
    assert parse_size("1.5g") == 1_500_000_000 and parse_size(300) == 300 and parse_size("300") == 300
    assert parse_size(None) is None
    with pytest.raises(ValueError, match="not a size"):
        parse_size("20 parsecs")


def test_entries_are_fetched_once_verified_and_read_locally_after(served, tmp_path: Path) -> None:
    root, url, log, ids = served
    cache = ShardCache(tmp_path / "cache")
    for _ in range(2):  # the second pass reads nothing from the server
        (shard_set,) = ShardSet.resolve(url)
        shard_set = cached(shard_set, cache)
        got = [sample.scenario.scenario_id for sample in shard_set.iter_samples()]
        assert got == ids
        for shard in range(len(shard_set.entries)):  # the member-by-member path and range reads too
            shard_set.load(shard)
            shard_set.load_span(shard, 1, 3)
    tars = [path for path, _, _ in log.shard_requests() if path.endswith(".tar")]
    assert sorted(tars) == sorted(f"/synthetic/train/{e['path']}" for e in manifest(root)["shards"])  # once each
    records = [path for path, _, _ in log.shard_requests() if path.endswith(".json")]
    assert len(records) == len(set(records)) == 4
    for entry in manifest(root)["shards"]:  # content-addressed by the manifest's sha256, and that is its content
        stored = cache.path(entry["sha256"]).read_bytes()
        assert hashlib.sha256(stored).hexdigest() == entry["sha256"]
        assert stored == (root / "synthetic" / "train" / entry["path"]).read_bytes()


def _fetch_together(folder: str, url: str, sha256: str, size: int, barrier, out: str) -> None:
    from smartpretrain.schema.storage import storage_for
    from smartpretrain.schema.storage.cache import ShardCache

    cache = ShardCache(folder)
    barrier.wait()
    lease = cache.get(url, sha256, size, lambda sink: storage_for(url).read_into(url, sink))
    Path(out).write_bytes(bytes(lease.read()))


def test_processes_fetching_one_shard_at_once_fetch_it_once(served, tmp_path: Path) -> None:
    root, url, log, _ = served
    entry = manifest(root)["shards"][2]
    barrier = multiprocessing.get_context("fork").Barrier(4)
    processes = [multiprocessing.get_context("fork").Process(
        target=_fetch_together, args=(str(tmp_path / "cache"), url + entry["path"], entry["sha256"], entry["bytes"],
                                      barrier, str(tmp_path / f"out{i}"))) for i in range(4)]
    for process in processes:
        process.start()
    for process in processes:
        process.join(60)
        assert process.exitcode == 0
    assert [r[0] for r in log.shard_requests()] == [f"/synthetic/train/{entry['path']}"]  # one GET for four
    expected = (root / "synthetic" / "train" / entry["path"]).read_bytes()
    assert all((tmp_path / f"out{i}").read_bytes() == expected for i in range(4))


def test_least_recently_used_is_evicted_never_a_file_in_use(served, tmp_path: Path) -> None:
    root, url, log, _ = served
    entries = manifest(root)["shards"]
    limit = entries[0]["bytes"] + entries[1]["bytes"] + entries[2]["bytes"] // 2  # room for two shards
    cache = ShardCache(tmp_path / "cache", limit)
    (shard_set,) = ShardSet.resolve(url)
    shard_set = cached(shard_set, cache)

    def inside() -> set[int]:
        cache.wait()  # the fetches' renames done
        return {i for i, e in enumerate(entries) if cache.path(e["sha256"]).exists()}

    def read(shard: int) -> None:
        bytes(shard_set.read_shard(shard))

    read(0)
    read(1)
    assert inside() == {0, 1}
    time.sleep(0.02)
    read(0)  # a hit: 0 is now the most recently used
    time.sleep(0.02)
    read(2)
    assert inside() == {0, 2}  # 1, the least recently used, went
    held = [shard_set.storage.read(shard_set.location(i), mapped=True) for i in (0, 2)]  # in use (mapped)
    time.sleep(0.02)
    read(3)
    assert inside() == {0, 2, 3} and cache.size() > limit  # in use: kept, over the limit by them
    assert bytes(held[0][:10]) == (root / "synthetic" / "train" / entries[0]["path"]).read_bytes()[:10]
    del held  # the maps gone, the leases end
    time.sleep(0.02)
    read(1)
    assert inside() == {3, 1} and cache.size() <= limit  # the two least recently used went
    assert len([r for r in log.shard_requests() if r[0].endswith(".tar")]) == 5  # 0, 1, 2, 3, then 1 again


def test_bytes_that_do_not_match_the_manifest_are_not_cached(served, tmp_path: Path) -> None:
    root, url, log, _ = served
    (shard_set,) = ShardSet.resolve(url)  # the manifest read before the shard is swapped on the server
    entry = manifest(root)["shards"][1]
    tar = root / "synthetic" / "train" / entry["path"]
    data = bytearray(tar.read_bytes())
    data[len(data) // 2] ^= 0xFF
    tar.write_bytes(bytes(data))
    cache = ShardCache(tmp_path / "cache")
    with pytest.raises(ShardError, match=r"shard-000001.tar.*sha256 [0-9a-f]{64} does not match the manifest"):
        cached(shard_set, cache).read_shard(1)
    assert not cache.path(entry["sha256"]).exists() and cache.size() == 0
    with pytest.raises(CacheError, match="not a sha256"):
        cache.get("x", "../../etc/passwd", None, lambda sink: None)


def test_a_fetch_killed_half_way_leaves_no_entry_and_its_temp_is_removed(served, tmp_path: Path) -> None:
    """A process killed (SIGKILL) while it writes an entry: no file under the entry's name; the next reader
    fetches it again and the leftover temp file goes at the next eviction."""
    root, url, log, _ = served
    entry = manifest(root)["shards"][0]
    folder = tmp_path / "cache"
    cache = ShardCache(folder)
    pid = os.fork()
    if pid == 0:  # the child: write half of the entry the way _insert does, then die before the rename
        tmp = cache.path(entry["sha256"]).with_name(f".{entry['sha256']}.tmp-{os.getpid()}-dead")
        tmp.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(b"\0" * 100)
            f.flush()
            os.kill(os.getpid(), 9)
    os.waitpid(pid, 0)
    assert not cache.path(entry["sha256"]).exists()
    assert list(folder.glob("objects/*/.*.tmp-*"))
    (shard_set,) = ShardSet.resolve(url)
    data = bytes(cached(shard_set, cache).read_shard(0))
    assert data == (root / "synthetic" / "train" / entry["path"]).read_bytes()
    cache.wait()
    assert not list(folder.glob("objects/*/.*.tmp-*"))  # removed by the eviction after the insertion


def _blocked_fsync(monkeypatch) -> threading.Event:
    """os.fsync waits until the returned event is set: a disk slow to make the entry durable."""
    release, real = threading.Event(), os.fsync

    def fsync(fd: int) -> None:
        assert release.wait(30), "fsync never released"
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return release


def test_the_fetcher_reads_an_entry_before_it_is_durable_and_others_only_after(served, tmp_path: Path,
                                                                                monkeypatch) -> None:
    """The fetching process gets its checked bytes while the fsync is still waiting for the disk; no other process
    can take the entry (its lock is held exclusively, the final name does not exist) until it is durable; then the
    entry is in place, readable by others while the fetcher still maps it."""
    import fcntl

    root, url, _, _ = served
    entry = manifest(root)["shards"][1]
    expected = (root / "synthetic" / "train" / entry["path"]).read_bytes()
    release = _blocked_fsync(monkeypatch)
    cache = ShardCache(tmp_path / "cache")
    (shard_set,) = ShardSet.resolve(url)
    data = cached(shard_set, cache).storage.read(url + entry["path"], mapped=True)  # returns with fsync blocked
    assert bytes(data) == expected
    assert not cache.path(entry["sha256"]).exists()
    settling, checked_whole = cache.read_identity(entry["sha256"])
    assert checked_whole and settling is not None
    other = os.open(cache.folder / "locks" / f"{entry['sha256']}.lock", os.O_RDWR)  # another reader's lock
    try:
        with pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_SH | fcntl.LOCK_NB)  # it would wait, as for any fetch in progress
        release.set()
        cache.wait()
        assert cache.path(entry["sha256"]).read_bytes() == expected
        assert not list(cache.folder.glob("objects/*/.*.tmp-*"))
        renamed, checked_whole = cache.read_identity(entry["sha256"])
        assert checked_whole and renamed != settling  # the rename's new ctime: a new identity, still checked
        fcntl.flock(other, fcntl.LOCK_SH | fcntl.LOCK_NB)  # readable by others now, though still mapped here
        assert bytes(data[:10]) == expected[:10]
        with pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)  # but not evictable while mapped
    finally:
        os.close(other)
    del data
    assert ShardCache(tmp_path / "cache").read_identity(entry["sha256"])[1] is False  # another process's view


def test_a_crash_before_the_entry_is_durable_leaves_no_entry(served, tmp_path: Path) -> None:
    """The fetcher died (SIGKILL) while its fsync waited, its checked bytes possibly read already: no file under the
    entry's name, and the next fetch replaces it and removes the temp file."""
    root, url, log, _ = served
    entry = manifest(root)["shards"][0]
    expected = (root / "synthetic" / "train" / entry["path"]).read_bytes()
    folder = tmp_path / "cache"
    pid = os.fork()
    if pid == 0:
        try:
            os.fsync = lambda fd: os.kill(os.getpid(), 9)  # the crash, at the fsync
            (shard_set,) = ShardSet.resolve(url)
            ok = bytes(cached(shard_set, ShardCache(folder)).read_shard(0)) == expected
            time.sleep(10)  # the settling thread kills this process first
            os._exit(3 if ok else 4)
        finally:
            os._exit(5)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == 9
    cache = ShardCache(folder)
    assert not cache.path(entry["sha256"]).exists() and cache.size() == 0
    assert list(folder.glob("objects/*/.*.tmp-*"))  # the whole, checked temp file, never renamed
    (shard_set,) = ShardSet.resolve(url)
    assert bytes(cached(shard_set, cache).read_shard(0)) == expected
    cache.wait()
    assert cache.path(entry["sha256"]).read_bytes() == expected
    assert not list(folder.glob("objects/*/.*.tmp-*"))
    assert len([r for r in log.shard_requests() if r[0].endswith(".tar")]) == 2  # the dead fetch's and this one


def test_a_local_set_is_not_cached_and_an_unusable_folder_is_one_line(served, tmp_path: Path) -> None:
    root, _, _, _ = served
    (local,) = ShardSet.resolve(root / "synthetic" / "train")
    assert cached(local, ShardCache(tmp_path / "cache")) is local
    (tmp_path / "file").write_text("x")
    with pytest.raises(CacheError, match="cache folder .*file"):
        ShardCache(tmp_path / "file" / "cache")


def test_a_reader_waiting_for_a_fetch_is_not_held_up_by_other_readers_leases(served, tmp_path: Path) -> None:
    """Two DataLoader workers found a shard missing; one fetched it and kept reading it (its lease: the lock held
    shared). The other must then read the copy, not wait for an exclusive lock until the first lets go (it may be
    waiting for the second: they deadlocked)."""
    import fcntl

    root, url, log, _ = served
    entry = manifest(root)["shards"][0]
    cache = ShardCache(tmp_path / "cache")
    holder = os.open(cache.folder / "locks" / f"{entry['sha256']}.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(holder, fcntl.LOCK_SH)  # the first worker, between its fetch and its lease
    fetched: list[str] = []
    got: dict = {}

    def second_worker() -> None:
        lease = cache.get(url + entry["path"], entry["sha256"], entry["bytes"], lambda sink: fetched.append("!"))
        got["data"] = bytes(lease.read())

    thread = threading.Thread(target=second_worker, daemon=True)
    thread.start()
    time.sleep(0.3)
    assert thread.is_alive() and not fetched  # the entry is missing and being fetched by the other: it waits
    data = (root / "synthetic" / "train" / entry["path"]).read_bytes()
    cache.path(entry["sha256"]).parent.mkdir(parents=True, exist_ok=True)
    cache.path(entry["sha256"]).write_bytes(data)  # the first worker's fetch lands; it keeps its lease
    thread.join(10)
    try:
        assert not thread.is_alive(), "the second worker waits for the first worker's lease (a deadlock)"
        assert got["data"] == data and not fetched
    finally:
        os.close(holder)


def test_a_forked_or_pickled_cache_starts_with_its_own_free_lock(served, tmp_path: Path) -> None:
    """A DataLoader worker forked while one of the parent's threads held the cache's lock (a settling entry being
    renamed) must not inherit it held, and a spawned one gets the cache pickled: both fetch and read."""
    import pickle

    root, url, _, _ = served
    entry = manifest(root)["shards"][3]
    expected = (root / "synthetic" / "train" / entry["path"]).read_bytes()
    cache = ShardCache(tmp_path / "cache")
    (shard_set,) = ShardSet.resolve(url)
    with cache._guard:  # a parent's thread, in the middle of a rename
        pid = os.fork()
        if pid == 0:
            try:
                ok = bytes(cached(shard_set, cache).read_shard(3)) == expected
                cache.wait()
                os._exit(0 if ok and cache.path(entry["sha256"]).exists() else 1)
            finally:
                os._exit(2)
        deadline = time.monotonic() + 30
        while (done := os.waitpid(pid, os.WNOHANG)) == (0, 0) and time.monotonic() < deadline:
            time.sleep(0.05)
    if done == (0, 0):
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        pytest.fail("the forked child hung on the lock its parent held at the fork")
    assert os.WIFEXITED(done[1]) and os.WEXITSTATUS(done[1]) == 0
    copy = pickle.loads(pickle.dumps(cache))
    assert copy.folder == cache.folder and copy.read_identity(entry["sha256"])[1] is False  # it wrote nothing
    assert bytes(cached(shard_set, copy).read_shard(2)) == (root / "synthetic" / "train" /
                                                            manifest(root)["shards"][2]["path"]).read_bytes()


def test_an_entry_the_disk_cannot_make_durable_is_read_but_not_cached(served, tmp_path: Path, monkeypatch) -> None:
    """fsync fails (EIO) after the bytes were checked: the reader still gets them, a warning names the file, and
    nothing is left under the entry's name or as a temp file."""
    import errno

    root, url, _, _ = served
    entry = manifest(root)["shards"][3]

    def failing_fsync(fd: int) -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(os, "fsync", failing_fsync)
    cache = ShardCache(tmp_path / "cache")
    (shard_set,) = ShardSet.resolve(url)
    with pytest.warns(RuntimeWarning, match=r"shard-000003.tar: not cached, .* could not be made durable"):
        data = bytes(cached(shard_set, cache).read_shard(3))
        cache.wait()
    assert data == (root / "synthetic" / "train" / entry["path"]).read_bytes()
    assert not cache.path(entry["sha256"]).exists() and not list(cache.folder.glob("objects/*/.*.tmp-*"))
    assert cache.read_identity(entry["sha256"]) == (None, False)
