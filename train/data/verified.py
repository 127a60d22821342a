"""Which members of a stream's shards have had their bytes checked, so that each is hashed once per file, not once
per epoch and worker; and checking them ahead, off the decoding thread.

Checking every member's sha256 each time it is decoded cost about a fifth of a ShardStream's time (hashing runs at
~0.5 GB/s here, decoding at ~0.2 GB/s of records), in every epoch, where the peer loaders check nothing. A member
needs checking again only if its bytes can have changed, i.e. if the file holding them did: the same rule the
converter uses to trust a shard it wrote before (size + mtime, convert/inputs.py), made stricter with the inode,
device and ctime (which no user call can set back). So each member's check is recorded, in memory shared by every
DataLoader worker of the stream (inherited or pickled at worker start, like the stream's shared position), as the
identity of the file it was checked in; a member whose file still has that identity is not hashed again. Bytes read
from a server without a local copy have no file: they are always checked. A cache entry that this process just
fetched was hashed whole as it was written (schema/storage/cache.py): its members are recorded at once, not hashed
a second time (`read_tag`). The read-ahead threads (read_ahead.py) check the members this worker will take from a
shard before the decoder reaches them (hashlib releases the GIL), so the first epoch's checks mostly leave the
decoding thread too. A member whose check fails is never recorded: it is checked again where it is taken, which
raises or skips it as before.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
import threading
import time
from typing import Any

from smartpretrain.schema.codec import DecodeError
from smartpretrain.schema.shardset import LoadedShard, ShardSet
from smartpretrain.schema.storage import is_url
from smartpretrain.schema.storage.cache import CachedStorage

MAX_RECORDED = 50_000_000  # samples over which nothing is recorded (8 bytes each in shared memory)
CLAIM_WAIT_S = 1.0  # the longest the decoder waits for the read-ahead thread's check of a member


def local_file(shard_set: ShardSet, shard: int) -> str | None:
    """The local file a shard is read from (a local set's, or a remote set's cached copy), else None."""
    if not is_url(shard_set.root):
        return shard_set.location(shard)
    if isinstance(shard_set.storage, CachedStorage):
        return str(shard_set.storage.cache.path(shard_set.entries[shard]["sha256"]))
    return None


def file_identity(path: str | None) -> tuple[int, ...] | None:
    """(device, inode, size, mtime ns, ctime ns) of a file, or None."""
    if path is None:
        return None
    try:
        s = os.stat(path)
    except OSError:
        return None
    return s.st_dev, s.st_ino, s.st_size, s.st_mtime_ns, s.st_ctime_ns


def identity_tag(before: tuple[int, ...] | None, after: tuple[int, ...] | None) -> int:
    """A nonzero 63-bit tag for a file that had the same identity before and after it was read; 0 otherwise."""
    if before is None or before != after:
        return 0
    return (hash(before) & (2**62 - 1)) | 1


def read_tag(shard_set: ShardSet, shard: int, path: str | None, before: tuple[int, ...] | None) -> tuple[int, bool]:
    """(the identity tag of the file shard `shard` was just read from, whether its bytes were checked whole when
    that file was written). `before`: the file's identity before the read.

    A cache entry is content-addressed and written only by the cache, whole (a rename), so the file it is read from
    now is the file that was mapped (or a later copy of the same checked bytes): its identity then is the tag, even
    when the entry appeared during the read (fetched by this process or another worker). That file is the entry's
    temp file while the process that fetched it is still making it durable (ShardCache.read_identity)."""
    storage = shard_set.storage
    if isinstance(storage, CachedStorage):
        now, checked_whole = storage.cache.read_identity(str(shard_set.entries[shard]["sha256"]))
        if now is not None:
            return identity_tag(now, now), checked_whole
    return identity_tag(before, file_identity(path)), False


def first_positions(counts: list[int]) -> list[int]:
    """The global sample position of each shard's first member (shards in order, `counts` samples each)."""
    return [0, *itertools.accumulate(counts)][:len(counts)]


class VerifiedMembers:
    """Per global sample position, the tag of the file its member was last checked in (0: never; minus the tag:
    being checked now by a thread of the process that reads it, which the other thread then leaves to it)."""

    def __init__(self, total: int) -> None:
        self._tags: Any = multiprocessing.RawArray("q", total) if 0 < total <= MAX_RECORDED else None

    def blob(self, loaded: LoadedShard, position: int, member: int, tag: int) -> memoryview:
        """Member `member` of `loaded` (global position `position`): checked unless it was checked in this file."""
        tags = self._tags
        if loaded.digests is None or not tag or tags is None:
            return loaded.blob(member)
        if tags[position] == -tag:  # the read-ahead thread is hashing it: its verdict, soon
            deadline = time.monotonic() + CLAIM_WAIT_S  # (a claim left by a process that died is not waited on)
            while tags[position] == -tag and time.monotonic() < deadline:
                time.sleep(0)
        if tags[position] == tag:
            _, offset, size = loaded.members[member]
            return memoryview(loaded.data)[offset:offset + size]
        return self._claim_and_check(loaded, position, member, tag)

    def _claim_and_check(self, loaded: LoadedShard, position: int, member: int, tag: int) -> memoryview:
        """Hash member `member` under a claim (minus the tag, so the other thread leaves it alone) and record it;
        DecodeError on a mismatch, the claim withdrawn (not recorded)."""
        self._tags[position] = -tag
        try:
            blob = loaded.blob(member)
        except BaseException:
            self._tags[position] = 0
            raise
        self._tags[position] = tag
        return blob

    def record_all(self, first_position: int, count: int, tag: int) -> None:
        """Record `count` members from global position `first_position` as checked in the file tagged `tag` (their
        whole shard was checked: read_tag)."""
        if tag and self._tags is not None and count > 0:
            self._tags[first_position:first_position + count] = [tag] * count

    def check_ahead(self, loaded: LoadedShard, first_position: int, members: list[int], tag: int,
                    stop: threading.Event | None = None) -> None:
        """Check `members` of `loaded` now (a read-ahead thread), last first, and record those that pass: the
        decoder takes them in order, checking itself those not recorded yet (read_ahead.py), and each leaves a
        member the other is hashing to it. Stop early once `stop` is set (its reader is done)."""
        tags = self._tags
        if loaded.digests is None or not tag or tags is None:
            return
        for member in reversed(members):
            if stop is not None and stop.is_set():
                return
            position = first_position + member
            if tags[position] == tag or tags[position] == -tag:
                continue
            with contextlib.suppress(DecodeError):  # not recorded: the decoder checks it again and reports it
                self._claim_and_check(loaded, position, member, tag)
