"""A local, size-limited cache of remote shard-set files, shared by every process of one machine.

Training from http(s)/s3/gs for many epochs read every shard from the server again each epoch. `ShardCache` keeps
the files on local disk, content-addressed by the sha256 the manifest gives (so a changed shard is a new entry,
never a stale hit, and the same shard reached by two URLs is one entry), and `CachedStorage` puts it in front of
any backend's reads without changing them: a shard or record read is answered from the cache, fetched once when
missing. What it guarantees:

- Verified: a file enters the cache only when its size and sha256 match the manifest's (records: the manifest's
  `index_sha256`), hashed piece by piece as it is downloaded and written (one pass; nothing held whole). The
  reader still checks what it decodes, as for a local file, except in the process that just wrote the entry and
  while the entry keeps the identity it had then (`read_identity`: it was checked whole on the way in).
- Atomic: written under a temp name, fsynced once, renamed, the folder fsynced once; a crash leaves a temp file
  that the next eviction removes, never an entry that looks complete.
- Usable before durable: the process that fetched a file reads it from its temp file at once, while a thread of its
  own fsyncs and renames it (the fsync's wait for the disk was on the reader's path: docs/figures.md). Other
  processes see the entry only after the rename, so the crash guarantee is unchanged; they wait for it as for any
  fetch, since the exclusive lock is held until the rename.
- Shared: each entry has a lock file (`flock`). A fetch holds it exclusively, so ranks and DataLoader workers of one
  machine that want the same shard fetch it once: the others wait and then read the copy (a fetcher takes the lock
  without waiting and retries: waiting for it would also wait for every reader's lease). A reader holds it shared
  for as long as it uses the file (a memory map lives as long as the map), so eviction never removes a file in use.
- Bounded: after each insertion, least-recently-used entries (a hit refreshes the mtime of the entry's lock file,
  never the entry's own) are removed until the cache is within `limit` bytes; files in use are skipped, so the
  cache exceeds the limit by at most them.

Where `fcntl` is missing (not POSIX) the cache works without locks: the rename still keeps every entry whole.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import mmap
import os
import re
import threading
import time
import uuid
import warnings
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from smartpretrain.schema.storage.base import RemoteError, Sink, Storage
from smartpretrain.schema.storage.lease import Lease, Settling

if TYPE_CHECKING:
    from smartpretrain.schema.shardset import ShardSet

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9, "t": 10**12,
          "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}
_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([a-z]*)\s*$")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
RETRY_S = 0.02  # how often a process waiting for another's fetch looks again


class CacheError(RemoteError):
    """A fetched file does not match the manifest (it is not cached), or the cache folder cannot be used."""


def parse_size(size: int | str | None) -> int | None:
    """Bytes from `20GB`, `512MiB`, `1.5T`, `300000` (decimal units; KiB/MiB/GiB/TiB binary); None stays None."""
    if size is None or isinstance(size, int):
        return size
    match = _SIZE.match(str(size).lower())
    if not match or match.group(2) not in _UNITS:
        raise ValueError(f"cache limit {size!r}: not a size (e.g. 20GB, 512MiB, 300000)")
    return int(float(match.group(1)) * _UNITS[match.group(2)])


_LIVE: weakref.WeakSet[ShardCache] = weakref.WeakSet()  # every ShardCache of this process, for the fork hook


def _after_fork_in_child() -> None:
    for cache in list(_LIVE):
        cache._fresh_state()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


class ShardCache:
    """Files of remote shard sets on local disk under `folder`, at most `limit` bytes (None: no limit)."""

    def __init__(self, folder: str | Path, limit: int | str | None = None) -> None:
        self.folder = Path(folder)
        self.limit = parse_size(limit)
        if self.limit is not None and self.limit < 0:
            raise ValueError(f"cache limit {limit!r} is negative")
        try:
            (self.folder / "objects").mkdir(parents=True, exist_ok=True)
            (self.folder / "locks").mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CacheError(f"cache folder {self.folder}: {exc.strerror or exc}") from exc
        if not os.access(self.folder / "objects", os.W_OK):
            raise CacheError(f"cache folder {self.folder}: not writable")
        self._inserted: dict[str, tuple[int, ...]] = {}  # entries this process wrote, as renamed: read_identity
        self._fresh_state()
        _LIVE.add(self)

    def _fresh_state(self) -> None:
        """What only this process's threads share. A forked child (a DataLoader worker) starts with it empty and
        its lock free: a lock held by a parent's thread at the fork would stay held in the child for ever."""
        self._settling: dict[str, tuple[int, ...]] = {}  # entries not renamed yet, as their temp file is
        self._guard = threading.Lock()  # a rename and its record change together (read_identity)
        self._settlers: set[threading.Thread] = set()

    def __getstate__(self) -> dict:
        """Pickled for a spawned DataLoader worker: what it wrote is the other process's (nothing to trust)."""
        return {"folder": self.folder, "limit": self.limit}

    def __setstate__(self, state: dict) -> None:
        self.folder, self.limit, self._inserted = state["folder"], state["limit"], {}
        self._fresh_state()
        _LIVE.add(self)

    def path(self, sha256: str) -> Path:
        return self.folder / "objects" / sha256[:2] / sha256

    def get(self, location: str, sha256: str, size: int | None, fetch: Callable[[Sink], None]) -> Lease:
        """The cached copy of the file at `location` (its manifest sha256 and size), fetched with `fetch(sink)` (the
        file's bytes written into `sink`: Storage.read_into) and checked as it arrives when it is not cached yet;
        one fetch per machine however many processes ask at once."""
        if not _SHA256.match(sha256):
            raise CacheError(f"{location}: {sha256!r} is not a sha256; it cannot be cached")
        path = self.path(sha256)
        lock = self._lock(sha256)
        try:
            while True:
                _flock(lock, "shared")  # waits only while another process fetches this entry
                data_fd = _open_if_whole(path, size)
                if data_fd is not None:
                    # A hit: the most recently used entry. Its lock file carries the time, not the entry, whose
                    # identity (mtime, ctime) must not change: readers' member checks are recorded by it.
                    with contextlib.suppress(OSError):
                        os.utime(self._lock_path(sha256))
                    return Lease(path, data_fd, lock)
                # Missing: fetch it under an exclusive lock, taken without waiting (a blocking request would wait
                # for every reader's lease, and a reader may be waiting for this process: a deadlock between the
                # DataLoader workers of one rank). Whoever holds it is fetching, or checking, briefly.
                _flock(lock, "unlock")
                if not _try_exclusive(lock):
                    time.sleep(RETRY_S)
                    continue
                found = _open_if_whole(path, size)
                if found is not None:  # fetched by another process meanwhile
                    os.close(found)
                    continue
                return self._insert(location, path, sha256, size, fetch, lock)
        except BaseException:
            if lock is not None:
                os.close(lock)
            raise

    def read_identity(self, sha256: str) -> tuple[tuple[int, ...] | None, bool]:
        """(the identity of the file entry `sha256` is read from now: device, inode, size, mtime ns, ctime ns; None
        when there is none), and whether its bytes were checked whole by this process: it wrote the entry and the
        entry still has the identity it had then (hashed piece by piece on the way in). An entry still settling is
        read from its temp file, whose identity this is; the rename gives it a new ctime, hence a new identity.
        While the file keeps an identity its bytes are the same (train/data/verified.py records members by it)."""
        with self._guard:
            if sha256 in self._settling:
                return self._settling[sha256], True
            try:
                after = _identity(os.stat(self.path(sha256)))
            except OSError:
                return None, False
            return after, self._inserted.get(sha256) == after

    def _insert(self, location: str, path: Path, sha256: str, size: int | None, fetch: Callable[[Sink], None],
                lock: int | None) -> Lease:
        """Fetch into a temp file, hashing each piece as it is written (one pass, nothing held whole), and check size
        and sha256; then a lease on the temp file, while a thread makes it durable (`_settle`). `lock`: the entry's
        lock, held exclusively; the lease and the thread share it from here on."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            with open(tmp, "wb") as f:
                sink = _CheckedFile(f)
                fetch(sink)
                if size is not None and sink.size != size:
                    raise CacheError(f"{location}: {sink.size} bytes, manifest says {size} (not cached)")
                digest = sink.hexdigest()
                if digest != sha256:
                    raise CacheError(f"{location}: sha256 {digest} does not match the manifest's {sha256} "
                                     "(not cached)")
            data_fd = os.open(tmp, os.O_RDONLY)
        except BaseException as exc:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            if isinstance(exc, OSError) and not isinstance(exc, RemoteError):
                raise CacheError(f"{location}: cannot write the cache copy {path}: {exc.strerror or exc}") from exc
            raise
        with self._guard:
            self._settling[sha256] = _identity(os.fstat(data_fd))
        settling = Settling(lock)
        # Not a daemon: the interpreter (a DataLoader worker's too) waits for it at exit, so an entry fetched at
        # the very end is kept; a kill leaves the temp file, removed by a later eviction.
        settler = threading.Thread(target=self._settle, args=(location, tmp, path, sha256, settling),
                                   name="shard-cache-settle")
        with self._guard:
            self._settlers.add(settler)
        try:
            settler.start()
        except RuntimeError:  # no thread to spare: settle before reading
            self._settle(location, tmp, path, sha256, settling)
        return Lease(tmp, data_fd, lock, settling)

    def _settle(self, location: str, tmp: Path, path: Path, sha256: str, settling: Settling) -> None:
        """Make the entry durable and put it in place, evict over the limit; then let other processes read the
        entry (the lock held shared until the lease ends). A failure only costs the entry: the lease still reads
        the checked bytes."""
        try:
            if self._make_durable(location, tmp, path, sha256):
                try:  # the entry is in place; what follows only keeps the folder within its limit
                    self.evict(keep=sha256)
                    _flock(settling.lock_fd, "shared")
                except OSError as exc:
                    warnings.warn(f"cache folder {self.folder}: cannot evict over the limit: {exc.strerror or exc}",
                                  RuntimeWarning, stacklevel=1)
        finally:
            settling.release()
            with self._guard:
                self._settlers.discard(threading.current_thread())

    def _make_durable(self, location: str, tmp: Path, path: Path, sha256: str) -> bool:
        """fsync the temp file once, rename it into place, fsync the folder once; False (the temp file removed, a
        warning said) when the disk refuses."""
        try:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            with self._guard:
                os.replace(tmp, path)
                self._inserted[sha256] = _identity(os.stat(path))
                del self._settling[sha256]
        except OSError as exc:
            with self._guard:
                self._settling.pop(sha256, None)
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            warnings.warn(f"{location}: not cached, the copy {path} could not be made durable: "
                          f"{exc.strerror or exc}", RuntimeWarning, stacklevel=1)
            return False
        _fsync_folder(path.parent)
        return True

    def wait(self) -> None:
        """Return once every entry this process fetched is durable and in place (or given up): before counting
        what the cache holds, or before the machine may go down."""
        while True:
            with self._guard:
                pending = [t for t in self._settlers if t.is_alive()]
            if not pending:
                return
            for thread in pending:
                thread.join()

    def entries(self) -> list[tuple[float, int, Path]]:
        """(last use, bytes, path) of every cached file; the last use is its lock file's mtime (set at each hit)."""
        found = []
        for path in (self.folder / "objects").glob("*/*"):
            if path.name.startswith("."):
                continue
            with contextlib.suppress(FileNotFoundError):
                stat = path.stat()
                try:
                    used = max(stat.st_mtime, self._lock_path(path.name).stat().st_mtime)
                except FileNotFoundError:
                    used = stat.st_mtime
                found.append((used, stat.st_size, path))
        return found

    def size(self) -> int:
        return sum(size for _, size, _ in self.entries())

    def evict(self, keep: str | None = None) -> None:
        """Remove least-recently-used entries not in use until within the limit, and temp files of dead fetches;
        `keep`: the entry just inserted, whose lock the caller holds."""
        for tmp in (self.folder / "objects").glob("*/.*.tmp-*"):
            owner = tmp.name[1:].split(".tmp-")[0]
            if owner == keep:  # its lock is ours (held exclusively): no one else is writing it
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
            else:
                self._remove_unless_locked(tmp, owner)
        if self.limit is None:
            return
        entries = sorted(self.entries())
        total = sum(size for _, size, _ in entries)
        for _, size, path in entries:
            if total <= self.limit:
                break
            if path.name != keep and self._remove_unless_locked(path, path.name):
                total -= size

    def _remove_unless_locked(self, path: Path, sha256: str) -> bool:
        lock = self._lock(sha256)
        try:
            if lock is not None:
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    return False  # in use, or being fetched
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            return True
        finally:
            if lock is not None:
                os.close(lock)

    def _lock_path(self, sha256: str) -> Path:
        return self.folder / "locks" / f"{sha256}.lock"

    def _lock(self, sha256: str) -> int | None:
        if fcntl is None:
            return None
        return os.open(self._lock_path(sha256), os.O_RDWR | os.O_CREAT, 0o644)


class _CheckedFile:
    """A Sink (storage/base.py) that writes to an open file and hashes what it writes, in the same pass."""

    def __init__(self, file: BinaryIO) -> None:
        self.file = file
        self.restart()

    def restart(self) -> None:
        self.file.seek(0)
        self.file.truncate()
        self.hasher = hashlib.sha256()
        self.size = 0

    def write(self, piece: bytes | memoryview) -> None:
        self.hasher.update(piece)  # hashlib releases the GIL for pieces over 2 KB, the write does too
        self.file.write(piece)
        self.size += len(piece)

    def hexdigest(self) -> str:
        return self.hasher.hexdigest()


def _identity(stat: os.stat_result) -> tuple[int, ...]:
    return stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns


def _fsync_folder(folder: Path) -> None:
    """Make a rename in `folder` durable, where the platform lets a folder be opened and synced."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _flock(fd: int | None, mode: str) -> None:
    if fd is not None:
        fcntl.flock(fd, {"shared": fcntl.LOCK_SH, "exclusive": fcntl.LOCK_EX, "unlock": fcntl.LOCK_UN}[mode])


def _try_exclusive(fd: int | None) -> bool:
    if fd is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _open_if_whole(path: Path, size: int | None) -> int | None:
    """A read descriptor of the cached file when it is there with the expected size (else None)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    if size is not None and os.fstat(fd).st_size != size:
        os.close(fd)
        return None
    return fd


class CachedStorage(Storage):
    """`inner`'s reads, with the files listed in `files` (location -> (sha256, size or None)) answered from
    `cache`; everything else (manifests, indexes, listings) goes to `inner` unchanged."""

    def __init__(self, inner: Storage, cache: ShardCache, files: dict[str, tuple[str, int | None]]) -> None:
        self.inner, self.cache, self.files = inner, cache, files

    def _lease(self, location: str) -> Lease | None:
        known = self.files.get(location)
        if known is None:
            return None
        return self.cache.get(location, known[0], known[1], lambda sink: self.inner.read_into(location, sink))

    def read(self, location: str, *, mapped: bool = False) -> bytes | mmap.mmap:
        lease = self._lease(location)
        return self.inner.read(location, mapped=mapped) if lease is None else lease.read(mapped)

    def read_range(self, location: str, offset: int, size: int) -> bytes:
        lease = self._lease(location)
        return self.inner.read_range(location, offset, size) if lease is None else lease.read_range(offset, size)

    def fill(self, location: str) -> None:
        """Fetch `location` into the cache unless it is there, reading nothing (train/data/cache_fill.py)."""
        lease = self._lease(location)
        if lease is not None:
            lease.close()

    def find_manifests(self, spec: str) -> list[str]:
        return self.inner.find_manifests(spec)

    def join(self, folder: str, relative: str) -> str:
        return self.inner.join(folder, relative)

    def folder(self, location: str) -> str:
        return self.inner.folder(location)

    def read_index(self, spec: str) -> tuple[str, bytes] | None:
        return self.inner.read_index(spec)

    def list_names(self, folder: str, suffix: str) -> list[str] | None:
        return self.inner.list_names(folder, suffix)

    def load_manifest(self, location: str) -> dict:
        return self.inner.load_manifest(location)


def cached(shard_set: ShardSet, cache: ShardCache | None) -> ShardSet:
    """`shard_set` reading its shards and shard records through `cache` when it is remote (a local set, or no
    cache: the set unchanged). Files the manifest gives no sha256 for (records before schema 1.1) are not cached."""
    from smartpretrain.schema.storage import is_url

    if cache is None or not is_url(shard_set.root):
        return shard_set
    files: dict[str, tuple[str, int | None]] = {}
    for shard, entry in enumerate(shard_set.entries):
        files[shard_set.location(shard)] = (str(entry["sha256"]), int(entry["bytes"]))
        if entry.get("index") and entry.get("index_sha256"):
            files[shard_set.where(entry["index"])] = (str(entry["index_sha256"]), None)
    return dataclasses.replace(shard_set, storage=CachedStorage(shard_set.storage, cache, files))


def settle(shard_sets: list[ShardSet]) -> None:
    """Wait until every entry that the caches of `shard_sets` fetched in this process is durable and in place: a
    reader calls it when it stops, so that what an epoch fetched is in the cache once the epoch is over."""
    for cache in {id(s.storage.cache): s.storage.cache for s in shard_sets if isinstance(s.storage, CachedStorage)
                  }.values():
        cache.wait()
