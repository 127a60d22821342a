"""The root index (`index.json`): which shard sets a tree, a server or a bucket holds, without listing anything.

HTTP cannot list folders and object stores list only with extra permissions, so a consumer handed a root URL has
no way to learn what is under it. `index.json` at the root names every set (dataset, split, schema version, codec,
track policy, counts, and its manifest's path relative to the index), is written by `sp-shards index DIR` for
static hosting and object stores, and is served by `sp-shards serve` at `GET /` and `/index.json`. The manifests
stay the authority: the index only says where they are; every reader still opens and checks them.
"""

from __future__ import annotations

import fnmatch
import json
from pathlib import Path

from smartpretrain.schema.manifest import MANIFEST_NAME, ManifestError, find_manifests, load_manifest
from smartpretrain.schema.setio import atomic_write
from smartpretrain.schema.versioning import SchemaVersionError

INDEX_NAME = "index.json"
INDEX_FORMAT = "smartpretrain.index"
INDEX_VERSION = 1


def index_entry(manifest: dict, relative_manifest: str) -> dict:
    """One set's line in the index: what a consumer chooses by, and where its manifest is."""
    converter = manifest.get("converter") or {}
    counts = manifest.get("counts", {})
    return {
        "dataset": manifest["dataset"],
        "split": manifest["split"],
        "schema_version": manifest.get("schema_version"),
        "codec": manifest.get("codec"),
        "track_policy": converter.get("track_filter"),
        "map_spacing_m": converter.get("map_spacing_m"),
        "config_hash": converter.get("config_hash"),
        "complete": bool(manifest.get("complete", True)),
        "scenarios": int(counts.get("written", 0)),
        "skipped": int(counts.get("skipped", 0)),
        "shards": len(manifest.get("shards", [])),
        "bytes": int(sum(int(s.get("bytes", 0)) for s in manifest.get("shards", []))),
        "manifest": relative_manifest,
    }


def build_index(root: Path) -> tuple[dict, list[str]]:
    """(the index of every set under the local folder `root`, the manifests left out and why). Manifests are found
    by walking the folder; part manifests of unfinished `--part` runs are not sets, and a manifest this reader
    cannot open (another schema major, damaged) is left out and named rather than listed."""
    root = Path(root)
    try:
        manifests = find_manifests(root) if root.is_dir() else []
    except ManifestError:
        manifests = []
    sets, problems = [], []
    for path in manifests:
        relative = path.relative_to(root).as_posix()
        if any(part.startswith(".") for part in Path(relative).parts):
            continue  # inside a hidden folder: a copy in progress, never served
        try:
            sets.append(index_entry(load_manifest(path), relative))
        except (ManifestError, SchemaVersionError) as exc:
            problems.append(f"{path}: {exc}")
    sets.sort(key=lambda e: (e["dataset"], e["split"], e["manifest"]))
    return {"format": INDEX_FORMAT, "version": INDEX_VERSION, "sets": sets}, problems


def index_bytes(index: dict) -> bytes:
    return (json.dumps(index, indent=2) + "\n").encode()


def write_index(root: Path) -> tuple[Path, dict, list[str]]:
    """Write `root/index.json` (temp + rename: a reader never sees half of it); returns its path, its content and
    the manifests left out."""
    index, problems = build_index(root)
    path = Path(root) / INDEX_NAME
    atomic_write(path, index_bytes(index))
    return path, index, problems


def check_index(raw: bytes | str, where: str) -> dict:
    """A parsed, checked index; ManifestError naming `where` when it is not one."""
    try:
        index = json.loads(raw)
    except ValueError as exc:
        raise ManifestError(f"{where}: not JSON ({exc})") from exc
    if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
        raise ManifestError(f"{where}: not a {INDEX_FORMAT} file")
    sets = index.get("sets")
    if not isinstance(sets, list) or not all(isinstance(s, dict) and isinstance(s.get("manifest"), str)
                                             for s in sets):
        raise ManifestError(f"{where}: 'sets' must be a list of entries with a 'manifest' path")
    for entry in sets:
        relative = entry["manifest"]
        if relative.startswith("/") or "://" in relative or ".." in relative.split("/"):
            raise ManifestError(f"{where}: manifest path {relative!r} must be relative and inside the index's folder")
        if not relative.endswith(".json"):
            raise ManifestError(f"{where}: manifest path {relative!r} is not a .json file")
    return index


def set_name(entry: dict) -> str:
    return f"{entry.get('dataset')}/{entry.get('split')}"


def select_entries(entries: list[dict], pattern: str, where: str) -> list[dict]:
    """The entries whose `dataset/split` matches `pattern` (a glob: `argoverse2/train`, `waymo/*`, `*/val`; a bare
    dataset name means all its splits); ManifestError listing what there is when nothing matches."""
    if "/" not in pattern:
        pattern += "/*"
    chosen = [e for e in entries if fnmatch.fnmatchcase(set_name(e), pattern)]
    if not chosen:
        there = ", ".join(sorted({set_name(e) for e in entries})) or "no sets"
        raise ManifestError(f"{where}: no set matches {pattern!r} (there: {there})")
    return chosen


__all__ = ["INDEX_FORMAT", "INDEX_NAME", "MANIFEST_NAME", "build_index", "check_index", "index_bytes", "index_entry",
           "select_entries", "set_name", "write_index"]
