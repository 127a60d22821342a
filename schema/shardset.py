"""A shard set wherever it is stored: found from what a user names, its shards read and checked, its samples.

`ShardSet.resolve(spec)` turns a local shard-set folder, a manifest path, a folder above manifests, an
`http(s)://.../manifest.json` or a folder URL ending in `/`, or an `s3://` / `gs://` prefix into its sets; the
scheme picks the backend (storage/). The manifest is the only thing read up front: it carries every shard's count,
size and sha256, which is all a reader needs to plan. Shard bytes and records are read later, only by whoever needs
them, and every read is checked: a shard's size and sha256 against the manifest (its sha256 member by member where
the shard record lists `member_sha256` and the manifest vouches for the record with `index_sha256`), its member
count, a record against `index_sha256`. `sp-shards` and train/data/stream.py read through this class only.
"""

from __future__ import annotations

import json
import mmap
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from smartpretrain.schema.catalog import check_index, index_entry, select_entries
from smartpretrain.schema.codec import DecodeError, decode
from smartpretrain.schema.scenario import Scenario
from smartpretrain.schema.shardfile import (
    Member,
    ShardError,
    iter_shard,
    member_digest_mismatch,
    record_members,
    tar_members,
    verify_record_bytes,
    verify_shard_bytes,
)
from smartpretrain.schema.storage import LocalStorage, RemoteError, Storage, is_url, storage_for


def _with_selection(spec: str | Path, select: str | None) -> tuple[str, str | None]:
    spec, fragment = split_selection(str(spec))
    return spec, select or fragment


def split_selection(spec: str) -> tuple[str, str | None]:
    """A URL's `#fragment` is a set selection (`http://host/#argoverse2/train`): fragments never reach a server,
    so the selection travels with the URL through every option that takes one. Local paths keep any `#`."""
    if is_url(spec) and "#" in spec:
        base, _, selection = spec.partition("#")
        return base, selection or None
    return spec, None


def unreadable(where: str, exc: OSError) -> ShardError:
    """A shard (or its record) that could not be read, as the ShardError a reader skips with `skip_corrupt`: after
    the retries the reader cannot tell a dead link from a damaged file, and either way the shard is unusable."""
    text = str(exc)
    if isinstance(exc, FileNotFoundError):
        detail = text.removeprefix(f"{where}: ") if isinstance(exc, RemoteError) else ""
        return ShardError(f"{where}: listed in the manifest but missing" + (f" ({detail})" if detail else ""))
    return ShardError(text if text.startswith(where) else f"{where}: {text}")


@dataclass(frozen=True)
class RawSample:
    """One stored sample: which set (its manifest's location) and shard (path in the manifest), its key and bytes."""

    manifest: str
    shard: str
    key: str
    blob: bytes


@dataclass(frozen=True)
class Sample:
    """One decoded sample and where it was stored (the shard's path or URL)."""

    shard: str
    key: str
    scenario: Scenario


@dataclass(frozen=True)
class LoadedShard:
    """A shard's bytes with its member index, and the member sha256s still to check (None: checked whole, or
    not at all without `verify`)."""

    where: str
    data: bytes | mmap.mmap
    members: list[Member]
    digests: list[str] | None

    def blob(self, member: int) -> memoryview:
        """Member `member`'s bytes (a view, no copy), checked against its record's sha256 when there is one;
        DecodeError when they do not match (the sample is as unusable as an undecodable one)."""
        _, offset, size = self.members[member]
        blob = memoryview(self.data)[offset:offset + size]
        if self.digests is not None and (problem := member_digest_mismatch(blob, self.digests[member])):
            raise DecodeError(problem)
        return blob


@dataclass(frozen=True)
class ShardSet:
    """One manifest: where its files are (a local folder or a folder URL), its entries, and how to read them."""

    root: str  # local folder path or folder URL ending in "/"
    manifest: dict
    source: str = ""  # the manifest's own location
    storage: Storage = field(default_factory=LocalStorage, compare=False, repr=False)

    # -- finding sets -----------------------------------------------------------------------------------------
    @staticmethod
    def locate(spec: str | Path, select: str | None = None) -> list[str]:
        """The manifest locations `spec` names (ManifestError when there is none); only a root index is read.

        `spec`: a manifest, a set's folder, a folder above sets, a root `index.json` (or a remote folder holding
        one: catalog.py), as a path or URL. `select` (or a URL's `#fragment`): keep the sets whose `dataset/split`
        matches this glob (`argoverse2/train`, `waymo/*`, `*/val`; a bare dataset name: all its splits).
        """
        spec, select = _with_selection(spec, select)
        indexed = ShardSet.indexed(spec)
        if indexed is None and select is None:
            return storage_for(spec).find_manifests(spec)  # nothing read: whoever opens a set reads its manifest
        return [entry["location"] for entry in ShardSet._entries(spec, indexed, select)]

    @staticmethod
    def catalog(spec: str | Path, select: str | None = None) -> list[dict]:
        """What `spec` holds, one index entry per set (catalog.index_entry, plus its manifest's `location`): from
        the root index where there is one, else from each manifest found."""
        spec, select = _with_selection(spec, select)
        return ShardSet._entries(spec, ShardSet.indexed(spec), select)

    @staticmethod
    def _entries(spec: str, indexed: list[dict] | None, select: str | None) -> list[dict]:
        if indexed is None:
            storage = storage_for(spec)
            indexed = [{**index_entry(storage.load_manifest(location), location), "location": location}
                       for location in storage.find_manifests(spec)]
        return select_entries(indexed, select, spec) if select is not None else indexed

    @staticmethod
    def indexed(spec: str) -> list[dict] | None:
        """The entries of the root index `spec` names, each with its manifest's location; None without one."""
        storage = storage_for(spec)
        found = storage.read_index(spec)
        if found is None:
            return None
        location, raw = found
        folder = storage.folder(location)
        return [{**entry, "location": storage.join(folder, entry["manifest"])}
                for entry in check_index(raw, location)["sets"]]

    @staticmethod
    def locate_all(specs: Iterable[str | Path]) -> list[str]:
        """The manifests of several specs, each once, sorted (local paths as paths sort, then URLs)."""
        found: dict[tuple[int, Path | str], str] = {}
        for spec in specs:
            for location in ShardSet.locate(spec):
                found[(1, location) if is_url(location) else (0, Path(location))] = location
        return [found[key] for key in sorted(found)]

    @classmethod
    def open(cls, location: str | Path) -> ShardSet:
        """The set of the manifest at `location`, its manifest read and checked (format, schema, keys)."""
        location = str(location)
        storage = storage_for(location)
        return cls(storage.folder(location), storage.load_manifest(location), location, storage)

    @classmethod
    def resolve(cls, spec: str | Path, select: str | None = None) -> list[ShardSet]:
        """Every set `spec` names (`select`: as in `locate`), each manifest read and checked."""
        return [cls.open(location) for location in cls.locate(spec, select)]

    # -- what the manifest says ---------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return f"{self.manifest['dataset']}/{self.manifest['split']}@{self.root}"

    @property
    def entries(self) -> list[dict]:
        return self.manifest["shards"]

    @property
    def counts(self) -> list[int]:
        return [int(e["count"]) for e in self.entries]

    def where(self, relative: str) -> str:
        """The location of a file of this set (a path from the manifest, or e.g. `skipped.jsonl`)."""
        return self.storage.join(self.root, relative)

    def location(self, shard: int) -> str:
        """Where shard `shard` is: its path or URL."""
        return self.where(self.entries[shard]["path"])

    # -- reading files --------------------------------------------------------------------------------------
    def read_optional(self, relative: str) -> bytes | None:
        """A file of this set, or None when it is not there; other read errors are raised."""
        try:
            return bytes(self.storage.read(self.where(relative)))
        except FileNotFoundError:
            return None

    def unlisted_shards(self) -> list[str] | None:
        """Locations of `.tar` files in the set's folder that the manifest does not list; None where the folder
        cannot be listed (HTTP)."""
        names = self.storage.list_names(self.root, ".tar")
        if names is None:
            return None
        listed = {entry["path"] for entry in self.entries}
        return [self.where(name) for name in names if name not in listed]

    def read_shard(self, shard: int, verify: bool = True, whole_sha256: bool = True) -> bytes | mmap.mmap:
        """The whole shard, its size checked against the manifest when `verify` and also its sha256 when
        `whole_sha256` (a reader that checks each member it decodes against `member_sha256` skips the latter, and
        gets a memory map of a local shard, so it only touches the pages of the members it decodes)."""
        entry = self.entries[shard]
        where = self.location(shard)
        try:
            data = self.storage.read(where, mapped=not (verify and whole_sha256))  # map what is not hashed whole
        except (RemoteError, FileNotFoundError) as exc:
            raise unreadable(where, exc) from exc
        if verify:
            verify_shard_bytes(where, data, entry, whole_sha256)
        return data

    def record(self, shard: int, verify: bool = True) -> dict | None:
        """The per-shard record, checked against the manifest's `index_sha256` when it has one (a mismatch is an
        error: the record is what per-member checks trust); None when there is no readable record. A record the
        network would not deliver after the retries is a ShardError: its shard cannot be read either, and asking
        again for the whole shard would only spend the retry budget twice."""
        entry = self.entries[shard]
        if not entry.get("index"):
            return None
        where = self.where(entry["index"])
        try:
            raw = self.storage.read(where)
        except RemoteError as exc:
            if isinstance(exc, FileNotFoundError):
                return None
            raise unreadable(where, exc) from exc
        except OSError:
            return None
        if verify:
            verify_record_bytes(where, raw, entry)
        try:
            return json.loads(raw)
        except ValueError:
            return None

    def vouched_digests(self, shard: int, record: dict | None) -> bool:
        """Whether `record` lists every member's sha256 and the manifest vouches for the record (`index_sha256`)."""
        entry = self.entries[shard]
        listed = record.get("member_sha256") if isinstance(record, dict) else None
        return bool(entry.get("index_sha256")) and isinstance(listed, list) and len(listed) == entry["count"]

    def record_members(self, shard: int) -> tuple[list[Member], list[str] | None] | None:
        """(members, their sha256 or None) of a shard from its record alone, without reading the shard (digests
        only from a record the manifest vouches for); None when it has no usable record."""
        record = self.record(shard)
        if record is None:
            return None
        try:
            members = record_members(record)
        except (ValueError, KeyError, TypeError):
            return None
        digests = [str(d) for d in record["member_sha256"]] if self.vouched_digests(shard, record) else None
        return members, digests

    def member_index(self, shard: int, data: bytes | mmap.mmap, record: dict | None = None
                     ) -> tuple[list[Member], list[str] | None]:
        """(members, their sha256 or None): digests only from a record the manifest vouches for (`index_sha256`),
        so a reader may check members instead of the whole shard. Falls back to the tar's own headers."""
        entry = self.entries[shard]
        where = self.location(shard)
        members: list[Member] | None = None
        digests: list[str] | None = None
        if record is not None:
            try:
                members = record_members(record)
                if self.vouched_digests(shard, record):
                    digests = [str(d) for d in record["member_sha256"]]
            except (ValueError, KeyError, TypeError):
                members = None  # no usable record: fall back to the tar's own headers
        if members is None or any(o + s > len(data) for _, o, s in members):
            members, digests = tar_members(where, data), None
        if len(members) != entry["count"]:
            raise ShardError(f"{where}: {len(members)} samples, manifest says {entry['count']}")
        return members, digests

    def members(self, shard: int, data: bytes | mmap.mmap) -> list[Member]:
        """The member index from the per-shard record (or, without one, from the tar), checked against the count."""
        return self.member_index(shard, data, self.record(shard))[0]

    def load(self, shard: int, verify: bool = True) -> LoadedShard:
        """A shard ready to decode member by member. With a record the manifest vouches for, each member is checked
        when it is taken (`LoadedShard.blob`) instead of hashing the whole shard: a DataLoader worker decodes only
        its share of a shard's members; hashing every whole shard in each worker cost most of the second worker's
        gain (bench/README.md, "Figures behind the code")."""
        record = self.record(shard, verify)
        per_member = verify and self.vouched_digests(shard, record)
        data = self.read_shard(shard, verify, whole_sha256=not per_member)
        members, digests = self.member_index(shard, data, record)
        if per_member and digests is None:  # the record's offsets do not fit these bytes: check them whole
            verify_shard_bytes(self.location(shard), data, self.entries[shard])
        return LoadedShard(self.location(shard), data, members, digests if verify else None)

    def load_span(self, shard: int, first: int, stop: int, verify: bool = True) -> LoadedShard:
        """Members `first`..`stop - 1` of a shard, ready to decode (index 0 is member `first`). They are contiguous
        in the tar, so with a shard record they are fetched by ONE range read and each is checked against its
        `member_sha256` when taken (a reader that owns part of a shard never fetches the rest; `verify` needs the
        manifest to vouch for the record). Without a usable record the whole shard is read and checked whole."""
        entry, where = self.entries[shard], self.location(shard)
        if not 0 <= first < stop <= int(entry["count"]):
            raise ValueError(f"{where}: members {first}..{stop - 1} of {entry['count']}")
        index = self.record_members(shard)
        if index is not None and (index[1] is not None or not verify):
            members, digests = index
            if len(members) == int(entry["count"]) and members[-1][1] + members[-1][2] <= int(entry["bytes"]):
                base = members[first][1]
                end = members[stop - 1][1] + members[stop - 1][2]
                try:
                    data = self.storage.read_range(where, base, end - base)
                except (RemoteError, FileNotFoundError) as exc:
                    raise unreadable(where, exc) from exc
                if len(data) != end - base:
                    raise ShardError(f"{where}: range {base}+{end - base} returned {len(data)} bytes")
                span = [(key, offset - base, size) for key, offset, size in members[first:stop]]
                return LoadedShard(where, data, span, digests[first:stop] if verify and digests else None)
        whole = self.load(shard, verify)
        return LoadedShard(where, whole.data, whole.members[first:stop],
                           None if whole.digests is None else whole.digests[first:stop])

    def read_member(self, shard: int, member: Member, sha256: str | None = None) -> bytes:
        """One member's bytes by a range read (an HTTP Range request for a URL, `members` from the shard record):
        random access without reading the whole shard; checked against `sha256` (its `member_sha256`) when given."""
        where = self.location(shard)
        _, offset, size = member
        data = self.storage.read_range(where, offset, size)
        if len(data) != size:
            raise ShardError(f"{where}: range {offset}+{size} returned {len(data)} bytes")
        if sha256 is not None and (problem := member_digest_mismatch(data, sha256)):
            raise ShardError(f"{where}: range {offset}+{size}: {problem}")
        return data

    def record_failures(self, shard: int, data: bytes) -> list[str]:
        """What is wrong with a shard's record (schema 1.1 keys): its bytes vs the manifest's `index_sha256`, each
        member's bytes vs `member_sha256`. Empty for a sound record and for records that predate those keys."""
        entry = self.entries[shard]
        if not entry.get("index"):
            return []
        where = self.where(entry["index"])
        try:
            raw = self.storage.read(where)
        except OSError as exc:
            return [f"{where}: unreadable shard record ({exc})"]
        try:
            verify_record_bytes(where, raw, entry)
        except ShardError as exc:
            return [str(exc)]
        try:
            record = json.loads(raw)
            members, digests = record["members"], record.get("member_sha256")
        except (ValueError, KeyError, TypeError) as exc:
            return [f"{where}: not a shard record ({exc})"]
        if digests is None:
            return []
        if len(digests) != len(members):
            return [f"{where}: {len(digests)} member_sha256 for {len(members)} members"]
        return [f"{self.location(shard)}: {name}: sha256 does not match the shard record's member_sha256"
                for (name, offset, size), digest in zip(members, digests)
                if member_digest_mismatch(data[int(offset):int(offset) + int(size)], digest)]

    # -- samples --------------------------------------------------------------------------------------------
    def iter_raw(self) -> Iterator[RawSample]:
        """Every sample's bytes, each shard checked against its size and sha256 first, and its count after."""
        for shard, entry in enumerate(self.entries):
            where = self.location(shard)
            count = 0
            for key, blob in iter_shard(where, bytes(self.read_shard(shard))):
                count += 1
                yield RawSample(self.source, entry["path"], key, blob)
            if count != entry["count"]:
                raise ShardError(f"{where}: {count} samples, manifest says {entry['count']}")

    def iter_samples(self, verify: bool = True) -> Iterator[Sample]:
        """Every sample decoded, in stored order (checks as `iter_raw` when `verify`)."""
        for shard, entry in enumerate(self.entries):
            where = self.location(shard)
            count = 0
            for key, blob in iter_shard(where, bytes(self.read_shard(shard, verify))):
                try:
                    scenario = decode(blob)
                except DecodeError as exc:
                    raise ShardError(f"{where}: sample {key}: {exc}") from exc
                count += 1
                yield Sample(where, key, scenario)
            if verify and count != entry["count"]:
                raise ShardError(f"{where}: {count} samples, manifest says {entry['count']}")

