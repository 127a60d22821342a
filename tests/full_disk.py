"""A file handle on a disk with no room, for the full-disk tests of convert/serve (schema) and of sp-train."""

from __future__ import annotations

import errno
import os


class FullDisk:
    """A file opened for writing on a disk with no room: every write fails with ENOSPC, as write(2) would (and,
    like write(2)'s, the error names no file)."""

    def __init__(self, handle) -> None:
        self.handle = handle

    def write(self, data: bytes) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name: str):
        return getattr(self.handle, name)

    def __enter__(self) -> FullDisk:
        return self

    def __exit__(self, *exc: object) -> None:
        self.handle.close()
