"""A local, size-limited cache of remote shard-set files, shared by every process of one machine.

Training from http(s)/s3/gs for many epochs read every shard from the server again each epoch. `ShardCache` keeps
the files on local disk, content-addressed by the sha256 the manifest gives (so a changed shard is a new entry,
never a stale hit, and the same shard reached by two URLs is one entry), and `CachedStorage` puts it in front of
any backend's reads without changing them: a shard or record read is answered from the cache, fetched once when
missing. What it guarantees:

- Verified: a file enters the cache only when its size and sha256 match the manifest's (records: the manifest's
  `index_sha256`), hashed piece by piece as it is downloaded and written (one pass; nothing held whole). The
  reader still checks what it decodes, as for a local file, except in the process that just wrote the entry and
  while the entry keeps the identity it had then (`verified_identity`: it was checked whole on the way in).
- Atomic: written under a temp name, fsynced once, renamed, the folder fsynced once; a crash leaves a temp file
  that the next eviction removes, never an entry that looks complete.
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
import time
import uuid
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from smartpretrain.schema.storage.base import RemoteError, Sink, Storage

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


class Lease:
    """A cached file open for reading, its entry's lock held shared until `close` (eviction skips it)."""

    def __init__(self, path: Path, data_fd: int, lock_fd: int | None) -> None:
        self.path, self._data_fd, self._lock_fd = path, data_fd, lock_fd

    def size(self) -> int:
        return os.fstat(self._data_fd).st_size

    def read(self, mapped: bool = False) -> bytes | mmap.mmap:
        """The whole file: a read-only memory map (the lease then ends with the map) or bytes (it ends now)."""
        size = self.size()
        if mapped and size > 0:
            data = mmap.mmap(self._data_fd, 0, access=mmap.ACCESS_READ)
            weakref.finalize(data, self.close)
            return data
        try:
            return os.pread(self._data_fd, size, 0)
        finally:
            self.close()

    def read_range(self, offset: int, size: int) -> bytes:
        try:
            return os.pread(self._data_fd, size, offset)
        finally:
            self.close()

    def close(self) -> None:
        for fd in (self._data_fd, self._lock_fd):
            if fd is not None and fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._data_fd = self._lock_fd = -1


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
        self._inserted: dict[str, tuple[int, ...]] = {}  # entries this process wrote: verified_identity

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
                self._insert(location, path, sha256, size, fetch)
                self.evict(keep=sha256)
        except BaseException:
            if lock is not None:
                os.close(lock)
            raise

    def verified_identity(self, sha256: str) -> tuple[int, ...] | None:
        """(device, inode, size, mtime ns, ctime ns) of entry `sha256` as this process wrote it, its bytes checked
        whole on the way in; None when this process did not write it. While the entry keeps that identity its
        bytes are the checked ones (train/data/verified.py: its members need no check of their own)."""
        return self._inserted.get(sha256)

    def _insert(self, location: str, path: Path, sha256: str, size: int | None, fetch: Callable[[Sink], None]
                ) -> None:
        """Fetch into a temp file, hashing each piece as it is written (one pass, nothing held whole); check size
        and sha256; fsync the file once, rename it into place, fsync the folder once."""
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
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            _fsync_folder(path.parent)
            self._inserted[sha256] = _identity(os.stat(path))
        except RemoteError:
            raise
        except OSError as exc:
            raise CacheError(f"{location}: cannot write the cache copy {path}: {exc.strerror or exc}") from exc
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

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
