"""`sp-shards mirror`: copy shard sets from wherever they are (a URL, a bucket, a folder) into a local folder,
every byte checked before it lands, resumable.

Each file is written under a hidden temp name and renamed only once it is whole and checked (setio.atomic_write),
and a set's manifest is written last, only when every one of its shards is there: a killed mirror never leaves a
file, or a set, that looks complete. A rerun keeps each shard whose local copy still matches the manifest (size and
sha256, its record's sha256) and fetches the rest. Checks on what is fetched: the manifest (format, schema major),
each shard record against the manifest's `index_sha256`, each shard's size and sha256 against the manifest, each
member against the record's `member_sha256`, the member count against the manifest's.

A set folder that already holds files its manifest does not list (a stray shard, files of another set) is refused,
naming them, before anything is fetched: a mirror never reports a folder complete that `validate` would fail, and it
never deletes what it did not write. Shard paths may name sub-folders of the set; a path that leaves the set's
folder (`..`, absolute, through a symlink) is refused. A set that cannot be read or is refused is reported and the
other sets go on.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from smartpretrain.schema.catalog import INDEX_NAME, select_entries, write_index
from smartpretrain.schema.manifest import MANIFEST_NAME, SKIPPED_NAME, ManifestError
from smartpretrain.schema.progress import progress_bar
from smartpretrain.schema.setio import atomic_write, sha256_file
from smartpretrain.schema.shardfile import (
    ShardError,
    member_digest_mismatch,
    record_members,
    tar_members,
    verify_record_bytes,
)
from smartpretrain.schema.shardset import ShardSet, split_selection
from smartpretrain.schema.storage import RemoteError
from smartpretrain.schema.versioning import SchemaVersionError

_TEMP = re.compile(r"^\.(.+)\.tmp-(\d+)$")  # setio.atomic_write's temp names


@dataclass
class MirroredSet:
    """What a mirror did for one set."""

    name: str  # dataset/split
    source: str  # the manifest's location
    folder: Path
    fetched: int = 0  # shards downloaded in this run
    kept: int = 0  # shards already here and verified
    failures: list[str] = field(default_factory=list)  # one line per shard that failed a check
    refused: str | None = None  # why the whole set was not mirrored (unreadable, or its folder holds other files)

    @property
    def complete(self) -> bool:
        return not self.failures and self.refused is None


def safe_relative(path: str, where: str) -> PurePosixPath:
    """A path from a remote manifest or index, refused unless it stays inside the destination folder (sub-folders
    are fine)."""
    relative = PurePosixPath(path)
    if (relative.is_absolute() or ".." in relative.parts or not relative.parts or "\\" in path or "\x00" in path
            or any(part.startswith(".") for part in relative.parts)):
        raise ManifestError(f"{where}: path {path!r} leaves its folder or is hidden; refusing to write it")
    return relative


def inside(folder: Path, relative: str, where: str) -> Path:
    """`folder / relative`, its folders made, refused when a symlink on the way leads out of `folder`."""
    target = folder / safe_relative(relative, where)
    root, parent = folder.resolve(), target.parent.resolve()  # symlinks of the parts that exist, followed
    if root != parent and root not in parent.parents:
        raise ManifestError(f"{where}: path {relative!r} leads out of {folder} (a symlink); refusing to write it")
    target.parent.mkdir(parents=True, exist_ok=True)
    return target


def strays(folder: Path, manifest: dict, others: set[Path]) -> list[str]:
    """Files under a set's folder that its manifest does not list (paths relative to the folder): hidden files
    (temp files) and the folders of other sets (`others`, or any holding a manifest) are not looked into."""
    listed = {MANIFEST_NAME, SKIPPED_NAME, INDEX_NAME}
    listed.update(str(entry[key]) for entry in manifest["shards"] for key in ("path", "index") if entry.get(key))
    found: list[str] = []
    if not folder.is_dir():
        return found
    for current, subfolders, names in os.walk(folder):
        here = Path(current)
        subfolders[:] = sorted(d for d in subfolders if not d.startswith(".") and here / d not in others
                               and not (here / d / MANIFEST_NAME).is_file())
        for name in sorted(names):
            relative = (here / name).relative_to(folder).as_posix()
            if not name.startswith(".") and relative not in listed:
                found.append(relative)
    return found


def destinations(source: str, dest: Path, select: str | None = None) -> tuple[list[tuple[dict, Path]], bool]:
    """Each set `source` names (its index entry, with the manifest's `location`) and the local folder it goes to:
    the index's own layout where `source` has a root index, else `DEST/<dataset>/<split>/` (the converter's
    layout); and whether it had an index. Nothing but the index (or, without one, the manifests) is read."""
    spec, fragment = split_selection(source)
    select = select or fragment
    indexed = ShardSet.indexed(spec)
    if indexed is None:
        entries = ShardSet.catalog(spec, select)
    else:
        entries = select_entries(indexed, select, spec) if select is not None else indexed
    pairs = []
    for entry in entries:
        if indexed is not None:
            folder = dest / safe_relative(entry["manifest"], entry["location"]).parent
        else:
            folder = dest / safe_relative(f"{entry['dataset']}/{entry['split']}", entry["location"])
        pairs.append((entry, folder))
    folders = [folder for _, folder in pairs]
    if len(set(folders)) != len(folders):
        raise ManifestError(f"{source}: two sets would go to the same folder under {dest}; mirror them one by one")
    return pairs, indexed is not None


def _remove_dead_temps(folder: Path) -> None:
    """Temp files a killed mirror left behind (its process is gone); a live writer's are left alone."""
    for path in folder.rglob(".*.tmp-*"):
        match = _TEMP.match(path.name)
        if match is None:
            continue
        try:
            os.kill(int(match.group(2)), 0)
        except ProcessLookupError:
            path.unlink(missing_ok=True)
        except PermissionError:
            pass


def _kept(folder: Path, entry: dict) -> bool:
    """Whether the local copy of a shard (and its record) is the one the manifest describes."""
    shard = folder / safe_relative(entry["path"], str(folder))
    if not shard.is_file() or shard.stat().st_size != entry["bytes"] or sha256_file(shard) != entry["sha256"]:
        return False
    if entry.get("index"):
        record = folder / safe_relative(entry["index"], str(folder))
        if not record.is_file():
            return False
        if entry.get("index_sha256") and sha256_file(record) != entry["index_sha256"]:
            return False
    return True


def _fetch_shard(shard_set: ShardSet, shard: int, folder: Path) -> None:
    """Download, check and write one shard and its record (record first; the tar is what `_kept` tests first)."""
    entry = shard_set.entries[shard]
    where = shard_set.location(shard)
    raw_record: bytes | None = None
    record: dict | None = None
    if entry.get("index"):
        record_at = shard_set.where(entry["index"])
        try:
            raw_record = bytes(shard_set.storage.read(record_at))
        except (RemoteError, FileNotFoundError) as exc:
            raise ShardError(f"{record_at}: shard record unreadable ({exc})") from exc
        verify_record_bytes(record_at, raw_record, entry)
        try:
            record = json.loads(raw_record)
        except ValueError as exc:
            raise ShardError(f"{record_at}: not JSON ({exc})") from exc
    data = bytes(shard_set.read_shard(shard, verify=True))  # size and whole sha256 against the manifest
    members = tar_members(where, data)
    if len(members) != entry["count"]:
        raise ShardError(f"{where}: {len(members)} samples, manifest says {entry['count']}")
    if record is not None and isinstance(record.get("member_sha256"), list):
        try:
            listed = record_members(record)
        except (ValueError, KeyError, TypeError) as exc:
            raise ShardError(f"{shard_set.where(entry['index'])}: not a shard record ({exc})") from exc
        digests = record["member_sha256"]
        if len(digests) != len(listed) or len(listed) != entry["count"]:
            raise ShardError(f"{shard_set.where(entry['index'])}: {len(digests)} member_sha256 for "
                             f"{len(listed)} members, manifest says {entry['count']}")
        for (name, offset, size), digest in zip(listed, digests):
            if problem := member_digest_mismatch(data[offset:offset + size], str(digest)):
                raise ShardError(f"{where}: {name}: {problem}")
    if raw_record is not None:
        atomic_write(inside(folder, entry["index"], shard_set.source), raw_record)
    atomic_write(inside(folder, entry["path"], shard_set.source), data)


def _check_folder(shard_set: ShardSet, folder: Path, raw_manifest: bytes, others: set[Path]) -> None:
    """Refuse (ManifestError) a folder that holds another set, or files this set's manifest does not list."""
    local_manifest = folder / MANIFEST_NAME
    if local_manifest.is_file() and local_manifest.read_bytes() != raw_manifest:
        raise ManifestError(f"{folder} already holds another shard set (its {MANIFEST_NAME} differs from "
                            f"{shard_set.source}): mirror into another folder")
    for entry in shard_set.entries:
        for key in ("path", "index"):
            if entry.get(key):
                safe_relative(entry[key], shard_set.source)
    extra = strays(folder, shard_set.manifest, others)
    if extra:
        shown = ", ".join(extra[:5]) + (f" and {len(extra) - 5} more" if len(extra) > 5 else "")
        raise ManifestError(f"{folder} holds {len(extra)} file(s) the manifest of {shard_set.source} does not list "
                            f"({shown}): a reader would count them as part of the set, so nothing is mirrored there; "
                            f"remove them or mirror into another folder")


def mirror_set(shard_set: ShardSet, folder: Path, *, jobs: int = 4, progress: bool = True,
               others: set[Path] | None = None) -> MirroredSet:
    """Mirror one set into `folder` (module docstring); failures are collected, the manifest written only when
    there are none. ManifestError when the set cannot be mirrored there at all; `others`: the folders of the other
    sets of this mirror (inside this one, they are not its strays)."""
    manifest = shard_set.manifest
    result = MirroredSet(f"{manifest['dataset']}/{manifest['split']}", shard_set.source, folder)
    try:
        raw_manifest = bytes(shard_set.storage.read(shard_set.source))
    except (RemoteError, FileNotFoundError) as exc:
        raise ManifestError(f"{shard_set.source}: no manifest ({exc})") from exc
    if json.loads(raw_manifest) != manifest:
        raise ManifestError(f"{shard_set.source}: changed while it was read (a set is immutable under its path)")
    _check_folder(shard_set, folder, raw_manifest, others or set())
    folder.mkdir(parents=True, exist_ok=True)
    _remove_dead_temps(folder)

    def one(shard: int) -> str | None:
        if _kept(folder, shard_set.entries[shard]):
            return "kept"
        try:
            _fetch_shard(shard_set, shard, folder)
        except (ShardError, ManifestError, RemoteError, SchemaVersionError) as exc:
            return f"failed: {exc}"
        return "fetched"

    bar = progress_bar(total=len(shard_set.entries), desc=result.name, unit="shard", disable=not progress)
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for outcome in pool.map(one, range(len(shard_set.entries))):
            bar.update(1)
            if outcome == "kept":
                result.kept += 1
            elif outcome == "fetched":
                result.fetched += 1
            else:
                result.failures.append(outcome.removeprefix("failed: "))
    bar.close()
    skipped = shard_set.read_optional(SKIPPED_NAME)
    if skipped is not None:
        atomic_write(folder / SKIPPED_NAME, skipped)
    if result.complete:
        atomic_write(folder / MANIFEST_NAME, raw_manifest)  # last: the set is usable from here on
    return result


def mirror(source: str, dest: Path, *, select: str | None = None, jobs: int = 4, progress: bool = True,
           on_set: Callable[[MirroredSet], None] | None = None) -> list[MirroredSet]:
    """Mirror every set `source` names into `dest`; a set that cannot be read or mirrored is reported (`refused`)
    and the others go on. Writes `dest/index.json` when the source had a root index, so the copy can be served or
    mirrored in turn."""
    dest = Path(dest)
    pairs, indexed = destinations(source, dest, select)
    folders = {folder for _, folder in pairs}
    results = []
    for entry, folder in pairs:
        try:
            result = mirror_set(ShardSet.open(entry["location"]), folder, jobs=jobs, progress=progress,
                                others=folders - {folder})
        except (ManifestError, ShardError, RemoteError, SchemaVersionError) as exc:
            result = MirroredSet(f"{entry.get('dataset')}/{entry.get('split')}", entry["location"], folder,
                                 refused=str(exc))
        results.append(result)
        if on_set is not None:
            on_set(result)
    if indexed:
        write_index(dest)
    return results
