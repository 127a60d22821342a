"""One shard's bytes: its scenario members, and its checks against the manifest entry and its shard record.

A shard is a tar of `<key>.scenario.msgpack` members (SCHEMA.md §1). Its manifest entry gives its size and sha256,
and from schema 1.1 the sha256 of its record (`index_sha256`), whose `member_sha256` lists every member's; so a
reader that decodes only some members of a shard can check just those (ShardSet.load).
"""

from __future__ import annotations

import hashlib
import io
import mmap
import tarfile
from collections.abc import Iterator
from pathlib import Path

from smartpretrain.schema.manifest import MEMBER_SUFFIX

Member = tuple[str, int, int]  # (key, data offset in the tar, size)


class ShardError(ValueError):
    """A shard does not match its manifest, or one of its samples cannot be decoded."""


def iter_shard(where: str | Path, data: bytes) -> Iterator[tuple[str, bytes]]:
    """(key, sample bytes) for each scenario member of a tar shard, in stored order; `where` names it in errors."""
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            for member in tar:
                if member.isfile() and member.name.endswith(MEMBER_SUFFIX):
                    handle = tar.extractfile(member)
                    assert handle is not None
                    yield member.name[: -len(MEMBER_SUFFIX)], handle.read()
    except tarfile.TarError as exc:
        raise ShardError(f"{where}: not a readable tar ({exc})") from exc


def tar_members(where: str, data: bytes | mmap.mmap) -> list[Member]:
    """The member index computed from the tar itself, for shard sets without per-shard records."""
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            return [(m.name[: -len(MEMBER_SUFFIX)], m.offset_data, m.size) for m in tar
                    if m.isfile() and m.name.endswith(MEMBER_SUFFIX)]
    except tarfile.TarError as exc:
        raise ShardError(f"{where}: not a readable tar ({exc})") from exc


def record_members(record: dict) -> list[Member]:
    """The member index a shard record lists (`members: [[name, data_offset, size]]`), keys without the suffix;
    ValueError, KeyError or TypeError when the record does not hold one."""
    return [(n[: -len(MEMBER_SUFFIX)] if n.endswith(MEMBER_SUFFIX) else n, int(o), int(s))
            for n, o, s in record["members"]]


def verify_shard_bytes(where: str, data: bytes | mmap.mmap, entry: dict, whole_sha256: bool = True) -> None:
    """Size, and sha256 unless the caller checks each member itself, against the manifest entry; `where` names
    the file or URL in errors."""
    if len(data) != entry["bytes"]:
        raise ShardError(f"{where}: {len(data)} bytes, manifest says {entry['bytes']} (truncated or replaced?)")
    if not whole_sha256:
        return
    digest = hashlib.sha256(data).hexdigest()
    if digest != entry["sha256"]:
        raise ShardError(f"{where}: sha256 {digest} does not match the manifest's {entry['sha256']}")


def verify_record_bytes(where: str | Path, raw: bytes, entry: dict) -> None:
    """A shard record's bytes against the manifest entry's `index_sha256` (schema 1.1; nothing to check before)."""
    if entry.get("index_sha256"):
        digest = hashlib.sha256(raw).hexdigest()
        if digest != entry["index_sha256"]:
            raise ShardError(f"{where}: sha256 {digest} does not match the manifest's {entry['index_sha256']}")


def member_digest_mismatch(blob: bytes | memoryview, expected: str) -> str | None:
    """Why a member's bytes are not the ones its record lists (None when they are)."""
    digest = hashlib.sha256(blob).hexdigest()
    return None if digest == expected else f"sha256 {digest} does not match the shard record's {expected}"
