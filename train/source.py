"""Resolve a shard-set entry point (folder, manifest, folder above manifests, or URL) into checked shard sets.

The manifest is the only thing read up front: it carries every shard's count, size and sha256, which is all the
stream needs to plan an epoch. Shard bytes and member indexes are read later, only by whoever needs them.
"""

from __future__ import annotations

import io
import json
import tarfile
from dataclasses import dataclass
from pathlib import Path

from smartpretrain.schema.manifest import (
    MANIFEST_NAME,
    MEMBER_SUFFIX,
    ManifestError,
    check_manifest,
    find_manifests,
    load_manifest,
)
from smartpretrain.schema.shards import ShardError, read_shard_bytes, verify_record_bytes, verify_shard_bytes

from .remote import FSSPEC_SCHEMES, RemoteError, _filesystem, fetch, is_url, join_url, parent_url

Member = tuple[str, int, int]  # (key, data offset in the tar, size)


def tar_members(where: str, data: bytes) -> list[Member]:
    """The member index computed from the tar itself, for shard sets without per-shard records."""
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:") as tar:
            return [(m.name[: -len(MEMBER_SUFFIX)], m.offset_data, m.size) for m in tar
                    if m.isfile() and m.name.endswith(MEMBER_SUFFIX)]
    except tarfile.TarError as exc:
        raise ShardError(f"{where}: not a readable tar ({exc})") from exc


@dataclass(frozen=True)
class ShardSet:
    """One manifest: where its files are (a local folder or a folder URL) and its shard entries."""

    root: str  # local folder path or folder URL ending in "/"
    manifest: dict

    @property
    def name(self) -> str:
        return f"{self.manifest['dataset']}/{self.manifest['split']}@{self.root}"

    @property
    def counts(self) -> list[int]:
        return [int(e["count"]) for e in self.manifest["shards"]]

    def location(self, shard: int) -> str:
        rel = self.manifest["shards"][shard]["path"]
        return join_url(self.root, rel) if is_url(self.root) else str(Path(self.root) / rel)

    def _read(self, relative: str) -> bytes:
        if is_url(self.root):
            return fetch(join_url(self.root, relative))
        return (Path(self.root) / relative).read_bytes()

    def read_shard(self, shard: int, verify: bool = True, whole_sha256: bool = True) -> bytes:
        """The whole shard, its size checked against the manifest when `verify` and also its sha256 when
        `whole_sha256` (a reader that checks each member it decodes against `member_sha256` skips the latter)."""
        entry = self.manifest["shards"][shard]
        where = self.location(shard)
        if not is_url(self.root):
            return read_shard_bytes(Path(where), entry, verify, whole_sha256, mapped=not whole_sha256)
        try:
            data = fetch(where)
        except RemoteError as exc:
            raise ShardError(f"{where}: {exc}") from exc
        if verify:
            verify_shard_bytes(where, data, entry, whole_sha256)
        return data

    def members(self, shard: int, data: bytes) -> list[Member]:
        """The member index from the per-shard record (or, without one, from the tar), checked against the count."""
        return self.member_index(shard, data, self.record(shard))[0]

    def vouched_digests(self, shard: int, record: dict | None) -> bool:
        """Whether `record` lists every member's sha256 and the manifest vouches for the record (`index_sha256`)."""
        entry = self.manifest["shards"][shard]
        listed = record.get("member_sha256") if isinstance(record, dict) else None
        return bool(entry.get("index_sha256")) and isinstance(listed, list) and len(listed) == entry["count"]

    def record(self, shard: int, verify: bool = True) -> dict | None:
        """The per-shard record, checked against the manifest's `index_sha256` when it has one (a mismatch is an
        error: the record is what per-member checks trust); None when there is no readable record."""
        entry = self.manifest["shards"][shard]
        if not entry.get("index"):
            return None
        try:
            raw = self._read(entry["index"])
        except (OSError, RemoteError):
            return None
        if verify:
            where = join_url(self.root, entry["index"]) if is_url(self.root) else Path(self.root) / entry["index"]
            verify_record_bytes(where, raw, entry)
        try:
            return json.loads(raw)
        except ValueError:
            return None

    def member_index(self, shard: int, data: bytes, record: dict | None = None
                     ) -> tuple[list[Member], list[str] | None]:
        """(members, their sha256 or None): digests only from a record the manifest vouches for (`index_sha256`),
        so a reader may check members instead of the whole shard. Falls back to the tar's own headers."""
        entry = self.manifest["shards"][shard]
        where = self.location(shard)
        members: list[Member] | None = None
        digests: list[str] | None = None
        if record is not None:
            try:
                members = [(n[: -len(MEMBER_SUFFIX)] if n.endswith(MEMBER_SUFFIX) else n, int(o), int(s))
                           for n, o, s in record["members"]]
                if self.vouched_digests(shard, record):
                    digests = [str(d) for d in record["member_sha256"]]
            except (ValueError, KeyError, TypeError):
                members = None  # no usable record: fall back to the tar's own headers
        if members is None or any(o + s > len(data) for _, o, s in members):
            members, digests = tar_members(where, data), None
        if len(members) != entry["count"]:
            raise ShardError(f"{where}: {len(members)} samples, manifest says {entry['count']}")
        return members, digests


class ShardSource:
    """Turn one entry point into its shard sets: a local shard-set folder, a manifest path, a folder above
    manifests, `http(s)://.../manifest.json`, a folder URL ending in `/`, or `s3://` / `gs://` (fsspec)."""

    @staticmethod
    def resolve(spec: str | Path) -> list[ShardSet]:
        spec = str(spec)
        if not is_url(spec):
            return [ShardSet(str(p.parent), load_manifest(p)) for p in find_manifests(Path(spec))]
        if spec.endswith(".json"):
            urls = [spec]
        elif spec.startswith(tuple(FSSPEC_SCHEMES)):
            fs = _filesystem(spec)
            base = spec.rstrip("/")
            scheme = spec.split("://", 1)[0] + "://"
            urls = [base + "/" + MANIFEST_NAME] if fs.exists(base + "/" + MANIFEST_NAME) else sorted(
                p if "://" in p else scheme + p for p in fs.glob(base + "/**/" + MANIFEST_NAME))
            if not urls:
                raise ManifestError(f"no {MANIFEST_NAME} at or under {spec}")
        else:  # an HTTP folder cannot be listed: it must hold the manifest itself
            urls = [join_url(spec, MANIFEST_NAME)]
        sets = []
        for url in urls:
            try:
                raw = fetch(url)
            except RemoteError as exc:
                raise ManifestError(f"{url}: no manifest ({exc})") from exc
            try:
                manifest = json.loads(raw)
            except ValueError as exc:
                raise ManifestError(f"{url}: not JSON ({exc})") from exc
            sets.append(ShardSet(parent_url(url), check_manifest(manifest, url)))
        return sets
