"""Write shard sets from the schema side (merge, split, filter) with the converter's guarantees.

The converter's writer lives in `convert/`, which depends on `schema/`; these tools must not import it back. So the
few primitives that make a set trustworthy are repeated here, to the same contract (SCHEMA.md §1): fixed tar
headers, temp + rename for every file, per-shard records with the member-offset index, manifest written last.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tarfile
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from .manifest import MANIFEST_NAME, MEMBER_SUFFIX, SKIPPED_NAME, load_manifest
from .scenario import Scenario
from .shards import ShardError, iter_shard, read_shard_bytes

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]")


def sample_key(dataset: str, split: str, scenario_id: str) -> str:
    """The webdataset key the converter gives a scenario (SCHEMA.md §1: unsafe characters become `_`)."""
    return f"{dataset}/{split}/{_UNSAFE.sub('_', scenario_id)}"


def shard_name(index: int) -> str:
    return f"shard-{index:06d}.tar"


def record_name(index: int) -> str:
    return f"shard-{index:06d}.json"


def atomic_write(path: Path, data: bytes) -> None:
    """Write under a temp name in the same folder, fsync, rename: a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def tar_bytes(members: list[tuple[str, bytes]]) -> tuple[bytes, list[list]]:
    """A tar with the converter's fixed headers and each member's `[name, data_offset, size]`."""
    buffer = io.BytesIO()
    index: list[list] = []
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            tar.addfile(info, io.BytesIO(data))
            index.append([name, tar.offset - len(data) - (-len(data) % tarfile.BLOCKSIZE), len(data)])
    return buffer.getvalue(), index


def member_digests(members: list[tuple[str, bytes]]) -> list[str]:
    """sha256 of each member's bytes, for the shard record's `member_sha256`: a reader that decodes only some
    members of a shard (a DataLoader worker, a Range request) checks just those, not the whole shard."""
    return [hashlib.sha256(data).hexdigest() for _, data in members]


def write_record(path: Path, record: dict) -> dict:
    """Write a per-shard record; returns it with `record_sha256` (its bytes' digest, for the manifest's
    `index_sha256`; not stored in the record itself, which cannot hold its own digest)."""
    data = json.dumps(record, indent=1).encode()
    atomic_write(path, data)
    return {**record, "record_sha256": hashlib.sha256(data).hexdigest()}


def record_entry(record: dict) -> dict:
    """A manifest `shards` entry for a written record."""
    entry = {"path": record["shard"], "count": record["count"], "bytes": record["bytes"], "sha256": record["sha256"],
             "index": record_name(record["index"])}
    if record.get("record_sha256"):
        entry["index_sha256"] = record["record_sha256"]
    return entry


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def sample_meta(blob: bytes) -> dict:
    """A sample's metadata without decompressing its arrays (cheap: msgpack only)."""
    envelope = msgpack.unpackb(blob, raw=False)
    return envelope["meta"]


@dataclass(frozen=True)
class RawSample:
    """One stored sample: which set and shard it came from, its key and its encoded bytes."""

    manifest_path: Path
    shard: str
    key: str
    blob: bytes


def iter_raw(manifest_path: Path, manifest: dict | None = None) -> Iterator[RawSample]:
    """Every sample's bytes of one set, each shard checked against its size and sha256 first."""
    manifest = manifest if manifest is not None else load_manifest(manifest_path)
    root = Path(manifest_path).parent
    for entry in manifest["shards"]:
        path = root / entry["path"]
        count = 0
        for key, blob in iter_shard(path, read_shard_bytes(path, entry)):
            count += 1
            yield RawSample(Path(manifest_path), entry["path"], key, blob)
        if count != entry["count"]:
            raise ShardError(f"{path}: {count} samples, manifest says {entry['count']}")


def track_block(scenarios: Iterable[Scenario]) -> dict:
    """The manifest's `tracks` block recomputed from stored rows (what a derived set still holds)."""
    total = complete = 0
    histogram: Counter = Counter()
    for sc in scenarios:
        counts = sc.valid[:, : sc.num_native_steps].sum(axis=1)
        total += len(counts)
        complete += int((counts == sc.num_native_steps).sum())
        histogram.update(counts.tolist())
    return {"tracks_total": total, "tracks_kept": total, "tracks_complete": complete,
            "retention": 1.0 if total else None,
            "valid_steps_histogram": {str(k): v for k, v in sorted(histogram.items())}}


class SetWriter:
    """Write a new shard set into `folder`: shards of `shard_size` samples, records, skipped.jsonl, manifest last.

    Refuses a folder that already holds a set, so a derived set never mixes with older files.
    """

    def __init__(self, folder: Path, shard_size: int) -> None:
        self.folder = Path(folder)
        if (self.folder / MANIFEST_NAME).exists() or any(self.folder.glob("shard-*.tar")):
            raise FileExistsError(f"{self.folder} already holds a shard set: choose an empty --out")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.shard_size = max(1, int(shard_size))
        self.records: list[dict] = []
        self._pending: list[tuple[str, bytes]] = []

    def add(self, key: str, blob: bytes) -> None:
        self._pending.append((key + MEMBER_SUFFIX, blob))
        if len(self._pending) >= self.shard_size:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        index = len(self.records)
        data, members = tar_bytes(self._pending)
        atomic_write(self.folder / shard_name(index), data)
        record = {"shard": shard_name(index), "index": index, "found": len(members), "count": len(members),
                  "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(), "skipped": [],
                  "members": members, "member_sha256": member_digests(self._pending)}
        self.records.append(write_record(self.folder / record_name(index), record))
        self._pending = []

    def finish(self, manifest: dict) -> dict:
        """Flush the last shard, then write skipped.jsonl and the manifest (with shards and counts filled in)."""
        self._flush()
        written = sum(r["count"] for r in self.records)
        manifest = {**manifest, "complete": True, "shards_planned": len(self.records),
                    "counts": {"found": written, "written": written, "skipped": 0}, "skip_reasons": {},
                    "shards": [record_entry(r) for r in self.records]}
        atomic_write(self.folder / SKIPPED_NAME, b"")
        atomic_write(self.folder / MANIFEST_NAME, json.dumps(manifest, indent=2).encode())
        return manifest


def agent_type_counts(scenarios: Iterable[Scenario]) -> dict[str, int]:
    from .enums import AgentType

    counts: Counter = Counter()
    for sc in scenarios:
        counts.update(AgentType(int(t)).name.lower() for t in np.asarray(sc.agent_type).tolist())
    return dict(sorted(counts.items()))
