"""Which source bytes a shard was made from, and whether they changed since: what makes a resume never stale.

Every shard records the content of its inputs (`record["inputs"]`: `[name, bytes, crc32c]` per source file, in
item order): AV2 both files of each scenario folder, AV1 each CSV plus the city maps, WOMD the records a shard
reads from each TFRecord file (a file holds ~500 scenarios and spans several shards, so only its own records count
for a shard). Names are relative (an AV2 file as `<id>/<file>`, others by file name), so a moved or copied source
tree still resumes, as `inputs_hash` already allows.

Why crc32c and a stat cache. On a CPU without SHA extensions, sha256 of every input is a noticeable share of a
scenario's conversion, crc32c (one hardware instruction) a negligible one (figures: bench/README.md, "Figures
behind convert/'s code"). The checksum detects changes, it does not have to resist an adversary, so crc32c.
Checking the content on every rerun would still mean reading every input of every finished shard again (AV2's
train split is ~50 GB, WOMD's ~160 GB: minutes on a network file system), so a rerun first compares each input's
size and mtime_ns with those seen when the shard was written; only an input whose size or mtime differs is read
and compared by content. A file that was touched or copied (new mtime, same bytes) is therefore recognised as
unchanged and its shard kept; an edit that restores the old size and mtime (rare: `touch -r`, or an editor keeping
mtimes) is not noticed, as with make or rsync.

The sizes and mtimes live in a sidecar `.shard-NNNNNN.stat.json`, not in the record: the record's sha256 is part of
the manifest, and both must stay a function of the input *content* (the same bytes converted from a fresh copy of
a dataset give the same manifest). The sidecar is a local cache: without it (a folder copied elsewhere) every input
of a finished shard is compared by content once and the sidecar written again.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import crc32c
from smartpretrain.schema.setio import atomic_write

CHUNK_BYTES = 1 << 20
STAT_SUFFIX = ".stat.json"


@dataclass(frozen=True)
class InputRef:
    """One source file a scenario reads: `spans` are the (offset, length) byte ranges it reads, None for all."""

    name: str
    path: str
    spans: tuple[tuple[int, int], ...] | None = None


def merge_refs(refs: Iterable[InputRef]) -> list[InputRef]:
    """One ref per file in first-seen order; spans of the same file joined in order (WOMD: a shard's records)."""
    merged: dict[str, InputRef] = {}
    for ref in refs:
        old = merged.get(ref.path)
        if old is None:
            merged[ref.path] = ref
        elif old.spans is not None and ref.spans is not None:
            merged[ref.path] = InputRef(old.name, old.path, old.spans + ref.spans)
        else:  # a whole-file read covers any span
            merged[ref.path] = InputRef(old.name, old.path, None)
    return list(merged.values())


def stat_entry(ref: InputRef) -> list:
    """`[name, size, mtime_ns]` of the file now (None, None where it is missing or unreadable)."""
    try:
        st = os.stat(ref.path)
    except OSError:
        return [ref.name, None, None]
    return [ref.name, st.st_size, st.st_mtime_ns]


def content_entry(ref: InputRef) -> list:
    """`[name, bytes read, crc32c hex]` of what the scenario reads from the file (None, None when missing)."""
    crc = 0
    total = 0
    try:
        with open(ref.path, "rb") as f:
            if ref.spans is None:
                for chunk in iter(lambda: f.read(CHUNK_BYTES), b""):
                    crc = crc32c.crc32c(chunk, crc)
                    total += len(chunk)
            else:
                for offset, length in ref.spans:
                    f.seek(offset)
                    data = f.read(length)
                    crc = crc32c.crc32c(data, crc)
                    total += len(data)
    except OSError:
        return [ref.name, None, None]
    return [ref.name, total, f"{crc:08x}"]


def fingerprint(refs: Sequence[InputRef]) -> tuple[list[list], list[list]]:
    """(content entries, stat entries) of the refs; each file is stat-ed before it is read, so a change made while
    it is read leaves an mtime older than the file and is caught by the next run."""
    stats = [stat_entry(ref) for ref in refs]
    return [content_entry(ref) for ref in refs], stats


def stat_path(out_dir: Path, shard: str) -> Path:
    return Path(out_dir) / f".{Path(shard).stem}{STAT_SUFFIX}"


def write_stats(out_dir: Path, shard: str, stats: list[list]) -> None:
    atomic_write(stat_path(out_dir, shard), json.dumps(stats).encode())


def read_stats(out_dir: Path, shard: str) -> list[list] | None:
    try:
        stats = json.loads(stat_path(out_dir, shard).read_bytes())
    except (OSError, ValueError):
        return None
    return stats if isinstance(stats, list) else None


class SharedInputs:
    """Inputs every shard of a run reads (AV1: the city maps, ~50-100 MB each): stat-ed once when the run starts
    and read at most once per run, however many shards are written or checked."""

    def __init__(self, refs: Sequence[InputRef]) -> None:
        self.refs = list(refs)
        self.stats = [stat_entry(ref) for ref in self.refs]
        self._content: list[list] | None = None

    @property
    def content(self) -> list[list]:
        if self._content is None:
            self._content = [content_entry(ref) for ref in self.refs]
        return self._content


def changed_input(refs: Sequence[InputRef], recorded: object, cached_stats: list | None,
                  shared: SharedInputs | None = None) -> tuple[str | None, list]:
    """(name of the first input whose content differs from the record, or None; the stats seen now).

    `recorded` and `cached_stats` list the shard's own inputs, then the shared ones. An input whose size and
    mtime_ns equal the cached ones is taken as unchanged without reading it.
    """
    shared = shared or SharedInputs([])
    now = [stat_entry(ref) for ref in refs] + shared.stats
    if not isinstance(recorded, list) or len(recorded) != len(now):
        return "(the list of inputs)", now
    if cached_stats is None or len(cached_stats) != len(now):
        cached_stats = [None] * len(now)
    for i, ref in enumerate([*refs, *shared.refs]):
        if cached_stats[i] == now[i]:
            continue
        content = content_entry(ref) if i < len(refs) else shared.content[i - len(refs)]
        if list(recorded[i]) != content:
            return ref.name, now
    return None, now
