"""Write shard sets with the guarantees readers rely on (SCHEMA.md §1): fixed tar headers, temp + rename for every
file, per-shard records with the member-offset index and member sha256s, the manifest written last; and refuse,
in one line, an output folder that cannot be written.

The converter's writer (convert/writer.py) and the schema-side tools that derive sets (merge, filter, split) both
write through these primitives, so a derived set is as trustworthy as a converted one. Reading is shardset.py's.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import tarfile
import tempfile
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from smartpretrain.schema.manifest import MANIFEST_NAME, MEMBER_SUFFIX, SKIPPED_NAME
from smartpretrain.schema.scenario import Scenario

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]")


def sample_key(dataset: str, split: str, scenario_id: str) -> str:
    """The webdataset key the converter gives a scenario (SCHEMA.md §1: unsafe characters become `_`)."""
    return f"{dataset}/{split}/{_UNSAFE.sub('_', scenario_id)}"


def shard_name(index: int) -> str:
    return f"shard-{index:06d}.tar"


def record_name(index: int) -> str:
    return f"shard-{index:06d}.json"


# Filesystems that are kernel interfaces, not storage: an output folder there cannot work, whatever the permissions.
VIRTUAL_FILESYSTEMS = frozenset({"proc", "sysfs", "devtmpfs", "devpts", "cgroup", "cgroup2", "debugfs", "tracefs",
                                 "securityfs", "configfs", "pstore", "bpf", "mqueue", "efivarfs", "fusectl"})
MOUNTS_FILE = Path("/proc/self/mounts")


class OutputError(ValueError):
    """An output path that cannot be written; the message names the path and why, in one line."""


def _existing_ancestor(path: Path) -> Path:
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _filesystem_of(path: Path) -> tuple[str, str] | None:
    """(mount point, filesystem type) holding `path`, from /proc/self/mounts (Linux); None where unknown."""
    try:
        lines = MOUNTS_FILE.read_text().splitlines()
    except OSError:
        return None
    best: tuple[str, str] | None = None
    target = os.path.realpath(path)
    for line in lines:
        fields = line.split()
        if len(fields) < 3:
            continue
        mount = fields[1].replace("\\040", " ")
        inside = target == mount or target.startswith(mount.rstrip("/") + "/")
        if inside and (best is None or len(mount) > len(best[0])):
            best = (mount, fields[2])
    return best


def describe_os_error(exc: OSError, path: Path | str | None = None, what: str = "", *, writing: bool = False) -> str:
    """One line for an OSError met with `path` (default: the error's own), the path and the reason in words.

    errno alone misleads here: mkdir under /proc says "No such file or directory", and a file standing where a
    folder must be says "File exists" or "Not a directory".
    """
    path = Path(path if path is not None else (exc.filename or "?"))
    prefix = f"{what} {path}" if what else str(path)
    ancestor = _existing_ancestor(path)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):  # the file may be there already (rewritten): name its disk
        folder = ancestor if ancestor.is_dir() else ancestor.parent
        return f"{prefix}: {full_disk(folder, _filesystem_of(folder), exc.errno == errno.EDQUOT)}"
    if ancestor.exists() and not ancestor.is_dir():
        return f"{prefix}: {ancestor} is a file, not a folder"
    filesystem = _filesystem_of(ancestor)
    if filesystem is not None and filesystem[1] in VIRTUAL_FILESYSTEMS:
        return f"{prefix}: {filesystem[0]} is a {filesystem[1]} filesystem (a kernel interface), it cannot hold output"
    if exc.errno == errno.EROFS:
        return f"{prefix}: {ancestor} is on a read-only file system"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"{prefix}: no permission to write in {ancestor}" if writing else f"{prefix}: permission denied"
    return f"{prefix}: {exc.strerror or exc}"


def full_disk(folder: Path, filesystem: tuple[str, str] | None, quota: bool = False) -> str:
    """Which filesystem is full, in words: its mount point and type (where /proc/self/mounts says) and what is
    left on it, so the user knows which disk to clear (the output's, not the current folder's)."""
    where = (f"the {filesystem[1]} filesystem mounted at {filesystem[0]}" if filesystem
             else f"the filesystem of {folder}")
    try:
        stats = os.statvfs(folder)
        left = (f" ({_size(stats.f_bavail * stats.f_frsize)} of {_size(stats.f_blocks * stats.f_frsize)} free with "
                f"the partial file removed)")
    except OSError:
        left = ""
    return f"{'disk quota exceeded' if quota else 'no space left'} on {where}{left}"


def _size(count: int) -> str:
    if count < 1024:
        return f"{count} B"
    value = count / 1024
    for unit in ("KiB", "MiB", "GiB"):
        if value < 1024:
            return f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} TiB"


def ensure_output_dir(path: Path, what: str = "--out", shown: Path | None = None) -> Path:
    """Create the folder `path` (with its parents) and check that a file can be written in it, before any work.

    Raises OutputError with one line naming the path (`shown`, e.g. the output file in that folder, if given) and
    the reason (a file in the way, no permission, a read-only or virtual filesystem), instead of a traceback from
    deep inside a run.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        message = describe_os_error(exc, path, what, writing=True)
        if shown is not None:
            message = message.replace(f"{what} {path}:", f"{what} {shown}:", 1)
        raise OutputError(message) from exc
    return path


def atomic_write(path: Path, data: bytes) -> None:
    """Write under a temp name in the same folder, fsync, rename: a reader never sees half a file. An OSError names
    `path` (a failed `write` names no file of its own, and a full disk must say which file and disk)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is None or Path(exc.filename) == tmp:
            exc.filename = str(path)
        raise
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
    from smartpretrain.schema.enums import AgentType

    counts: Counter = Counter()
    for sc in scenarios:
        counts.update(AgentType(int(t)).name.lower() for t in np.asarray(sc.agent_type).tolist())
    return dict(sorted(counts.items()))
