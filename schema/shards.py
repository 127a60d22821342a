"""Read local shard sets: verify each shard against its manifest and yield its scenarios."""

from __future__ import annotations

import hashlib
import io
import json
import mmap
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from .codec import DecodeError, decode
from .manifest import MEMBER_SUFFIX, find_manifests, load_manifest
from .scenario import Scenario


class ShardError(ValueError):
    """A shard does not match its manifest, or one of its samples cannot be decoded."""


@dataclass(frozen=True)
class Sample:
    shard: Path
    key: str
    scenario: Scenario


def read_shard_bytes(path: Path, entry: dict, verify: bool = True, whole_sha256: bool = True,
                     mapped: bool = False) -> bytes | mmap.mmap:
    """A shard's bytes; `mapped`: a read-only memory map instead of a copy, so a reader that decodes some members
    only touches their pages (each DataLoader worker reads its share of a shard, not all of it)."""
    try:
        if mapped and path.stat().st_size > 0:
            with open(path, "rb") as f:
                data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        else:
            data = path.read_bytes()
    except FileNotFoundError as exc:
        raise ShardError(f"{path}: listed in the manifest but missing") from exc
    if verify:
        verify_shard_bytes(str(path), data, entry, whole_sha256)
    return data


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


def record_failures(root: Path, entry: dict, data: bytes) -> list[str]:
    """What is wrong with a shard's record (schema 1.1 keys): its bytes vs the manifest's `index_sha256`, each
    member's bytes vs `member_sha256`. Empty for a sound record and for records that predate those keys."""
    if not entry.get("index"):
        return []
    path = root / entry["index"]
    try:
        raw = path.read_bytes()
    except OSError as exc:
        return [f"{path}: unreadable shard record ({exc})"]
    try:
        verify_record_bytes(path, raw, entry)
    except ShardError as exc:
        return [str(exc)]
    try:
        record = json.loads(raw)
        members, digests = record["members"], record.get("member_sha256")
    except (ValueError, KeyError, TypeError) as exc:
        return [f"{path}: not a shard record ({exc})"]
    if digests is None:
        return []
    if len(digests) != len(members):
        return [f"{path}: {len(digests)} member_sha256 for {len(members)} members"]
    return [f"{root / entry['path']}: {name}: sha256 does not match the shard record's member_sha256"
            for (name, offset, size), digest in zip(members, digests)
            if hashlib.sha256(data[int(offset):int(offset) + int(size)]).hexdigest() != digest]


def iter_shard(path: Path, data: bytes) -> Iterator[tuple[str, bytes]]:
    """(key, sample bytes) for each scenario member of a tar shard, in stored order."""
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            for member in tar:
                if member.isfile() and member.name.endswith(MEMBER_SUFFIX):
                    handle = tar.extractfile(member)
                    assert handle is not None
                    yield member.name[: -len(MEMBER_SUFFIX)], handle.read()
    except tarfile.TarError as exc:
        raise ShardError(f"{path}: not a readable tar ({exc})") from exc


def iter_manifest(manifest_path: Path, verify: bool = True) -> Iterator[Sample]:
    manifest = load_manifest(manifest_path)
    root = Path(manifest_path).parent
    for entry in manifest["shards"]:
        shard = root / entry["path"]
        count = 0
        for key, blob in iter_shard(shard, read_shard_bytes(shard, entry, verify)):
            try:
                scenario = decode(blob)
            except DecodeError as exc:
                raise ShardError(f"{shard}: sample {key}: {exc}") from exc
            count += 1
            yield Sample(shard, key, scenario)
        if verify and count != entry["count"]:
            raise ShardError(f"{shard}: {count} samples, manifest says {entry['count']}")


def iter_scenarios(path: Path, verify: bool = True) -> Iterator[Sample]:
    """Every scenario under a manifest, shard-set folder or folder of shard sets."""
    for manifest in find_manifests(Path(path)):  # raises ManifestError when there is none
        yield from iter_manifest(manifest, verify)
