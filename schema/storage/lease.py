"""A file of the local shard cache open for reading (schema/storage/cache.py), and the lock it holds.

A reader holds its entry's lock shared for as long as it uses the file (a memory map lives as long as the map), so
eviction never removes a file in use. An entry the process has just fetched is read before it is durable; its lock
is then shared with the thread that makes it durable (`Settling`), and released by whichever ends last.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import threading
import weakref
from pathlib import Path


class Lease:
    """A cached file open for reading, its entry's lock held shared until `close` (eviction skips it). A lease on an
    entry still settling (written, checked, not yet durable) shares its lock with the settling thread instead."""

    def __init__(self, path: Path, data_fd: int, lock_fd: int | None, settling: Settling | None = None) -> None:
        self.path, self._data_fd, self._lock_fd, self._settling = path, data_fd, lock_fd, settling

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
        if self._data_fd >= 0:
            with contextlib.suppress(OSError):
                os.close(self._data_fd)
        if self._settling is not None:
            self._settling.release()
        elif self._lock_fd is not None and self._lock_fd >= 0:
            with contextlib.suppress(OSError):
                os.close(self._lock_fd)
        self._data_fd = self._lock_fd = -1
        self._settling = None


class Settling:
    """The lock of an entry being made durable by a thread while its fetcher already reads it: closed by whichever
    of the two ends last (the lease's close never waits for the disk)."""

    def __init__(self, lock_fd: int | None) -> None:
        self.lock_fd = lock_fd
        self._users = 2
        self._guard = threading.Lock()

    def release(self) -> None:
        with self._guard:
            self._users -= 1
            last = self._users == 0
        if last and self.lock_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.lock_fd)
