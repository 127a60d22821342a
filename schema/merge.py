"""`sp-shards merge`: join the manifests of `sp-convert --part i/n` runs into one complete, checked set.

Parts may have run on different machines into different folders, or into one shared folder (where the last part to
finish already wrote `manifest.json`). Either way the result is what one run would have written: every shard of the
split present once with its sha256, the same converter config and schema everywhere, the manifest written last.
Shards from other folders are hard-linked (or copied) next to the new manifest so the set is self-contained and
servable as one versioned folder.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from smartpretrain.schema.manifest import MANIFEST_FORMAT, MANIFEST_NAME, SKIPPED_NAME, ManifestError, check_manifest
from smartpretrain.schema.setio import atomic_write, record_name, sha256_file
from smartpretrain.schema.versioning import parse_version

PART_GLOB = "manifest.part-*-of-*.json"


class MergeError(ValueError):
    """The inputs cannot be one shard set: mismatched config or schema, missing or damaged shards."""


@dataclass(frozen=True)
class Piece:
    """One input manifest (a part, or a complete manifest) and where it lives."""

    path: Path
    manifest: dict

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def planned(self) -> int:
        part = self.manifest.get("part")
        return int(part["shards_in_split"]) if part else int(self.manifest.get("shards_planned", 0))

    def describe(self) -> str:
        conv = self.manifest.get("converter") or {}
        return (f"{self.path} (schema {self.manifest.get('schema_version')}, config_hash "
                f"{conv.get('config_hash')})")


def find_pieces(paths: list[Path]) -> list[Piece]:
    """Part manifests (and complete manifests) at or under each path."""
    found: list[Path] = []
    for path in map(Path, paths):
        if path.is_file():
            found.append(path)
        elif path.is_dir():
            found += sorted(path.rglob(PART_GLOB)) + sorted(path.rglob(MANIFEST_NAME))
        else:
            raise MergeError(f"{path}: no such file or folder")
    if not found:
        raise MergeError(f"no {PART_GLOB} or {MANIFEST_NAME} under {', '.join(map(str, paths))}")
    pieces = []
    for path in dict.fromkeys(p.resolve() for p in found):
        try:
            raw = json.loads(path.read_text())
        except ValueError as exc:
            raise MergeError(f"{path}: not JSON ({exc})") from exc
        if not isinstance(raw, dict) or raw.get("format") != MANIFEST_FORMAT:
            raise MergeError(f"{path}: not a {MANIFEST_FORMAT} manifest")
        pieces.append(Piece(path, raw))
    return pieces


def _config_difference(a: dict, b: dict) -> str:
    keys = sorted(set(a) | set(b))
    diffs = [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if a.get(k) != b.get(k) and k != "config_hash"]
    return "; ".join(diffs) or "config_hash differs"


def check_consistent(pieces: list[Piece]) -> None:
    """One dataset/split, one schema major, one converter config: otherwise name both sides."""
    first = pieces[0]
    for other in pieces[1:]:
        for key in ("dataset", "split"):
            if other.manifest.get(key) != first.manifest.get(key):
                raise MergeError(f"{first.path} is {key} {first.manifest.get(key)!r} but {other.path} is "
                                 f"{other.manifest.get(key)!r}: merge one dataset/split at a time")
        if other.manifest.get("schema_version") != first.manifest.get("schema_version"):
            raise MergeError(f"schema versions differ: {first.describe()} and {other.describe()}")
        a, b = first.manifest.get("converter") or {}, other.manifest.get("converter") or {}
        if a.get("config_hash") != b.get("config_hash") or a != b:
            raise MergeError(f"converter configs differ: {first.describe()} and {other.describe()} "
                             f"({_config_difference(a, b)}); parts must be converted with the same options")
        if other.planned != first.planned:
            raise MergeError(f"{first.path} plans {first.planned} shards for the split, {other.path} "
                             f"{other.planned}: parts of different runs")
    for piece in pieces:  # after the pairwise check, so a 2.x part is reported as a mismatch first
        try:
            parse_version(str(piece.manifest.get("schema_version")))
            check_manifest(piece.manifest, str(piece.path))
        except (ManifestError, ValueError) as exc:
            raise MergeError(str(exc)) from exc


def _shard_index(entry: dict) -> int:
    name = entry.get("index") or entry["path"]
    return int(Path(name).stem.split("-")[-1])


def _collect(pieces: list[Piece]) -> dict[int, tuple[Piece, dict, dict]]:
    """shard index -> (piece, manifest entry, per-shard record), every shard present and matching its sha256."""
    chosen: dict[int, tuple[Piece, dict, dict]] = {}
    for piece in pieces:
        for entry in piece.manifest["shards"]:
            index = _shard_index(entry)
            if index in chosen:
                if chosen[index][1]["sha256"] != entry["sha256"]:
                    raise MergeError(f"shard {index} differs between {chosen[index][0].path} and {piece.path} "
                                     f"(sha256 {chosen[index][1]['sha256']} vs {entry['sha256']})")
                continue
            shard, record_path = piece.folder / entry["path"], piece.folder / entry.get("index", record_name(index))
            if not shard.is_file():
                raise MergeError(f"{shard}: listed in {piece.path} but missing")
            size, digest = shard.stat().st_size, sha256_file(shard)
            if size != entry["bytes"] or digest != entry["sha256"]:
                raise MergeError(f"{shard}: {size} bytes, sha256 {digest}; {piece.path} says {entry['bytes']} "
                                 f"bytes, sha256 {entry['sha256']}")
            try:
                record = json.loads(record_path.read_text())
            except (OSError, ValueError) as exc:
                raise MergeError(f"{record_path}: per-shard record unreadable ({exc})") from exc
            if record.get("sha256") != digest or record.get("count") != entry["count"]:
                raise MergeError(f"{record_path} does not describe {shard} (sha256 or count differ)")
            chosen[index] = (piece, entry, record)
    planned = pieces[0].planned
    missing = sorted(set(range(planned)) - set(chosen))
    if missing:
        parts = pieces[0].manifest.get("part", {}).get("count")
        hint = f" (parts {sorted({i % parts for i in missing})} of {parts} missing?)" if parts else ""
        raise MergeError(f"{len(missing)} of {planned} shards missing: {', '.join(map(str, missing[:10]))}"
                         f"{'...' if len(missing) > 10 else ''}{hint}")
    extra = sorted(set(chosen) - set(range(planned)))
    if extra:
        raise MergeError(f"shards {extra} lie outside the split's {planned} planned shards")
    return chosen


def _place(src: Path, dst: Path) -> None:
    """Bring a shard file next to the merged manifest: hard link where possible, else copy via a temp name."""
    if dst.exists() and os.path.samefile(src, dst):
        return
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _tracks(records: list[dict]) -> dict:
    total = kept = complete = 0
    histogram: Counter = Counter()
    for r in records:
        t = r["tracks"]
        total, kept, complete = total + t["tracks_total"], kept + t["tracks_kept"], complete + t["tracks_complete"]
        histogram.update({int(k): v for k, v in t["valid_steps_histogram"].items()})
    return {"tracks_total": total, "tracks_kept": kept, "tracks_complete": complete,
            "retention": round(kept / total, 4) if total else None,
            "valid_steps_histogram": {str(k): v for k, v in sorted(histogram.items())}}


def merge(paths: list[Path], out: Path) -> tuple[Path, dict]:
    """Check and join the pieces under `paths`; write the set's manifest at `out` (a .json path or a folder)."""
    pieces = find_pieces(paths)
    check_consistent(pieces)
    chosen = _collect(pieces)
    out = Path(out)
    manifest_path = out if out.suffix == ".json" else out / MANIFEST_NAME
    folder = manifest_path.parent
    folder.mkdir(parents=True, exist_ok=True)
    records = [chosen[i][2] for i in sorted(chosen)]
    for index in sorted(chosen):
        piece, entry, _ = chosen[index]
        _place(piece.folder / entry["path"], folder / entry["path"])
        _place(piece.folder / entry.get("index", record_name(index)), folder / entry.get("index", record_name(index)))
    first = pieces[0].manifest
    agents: Counter = Counter()
    reasons: Counter = Counter()
    for r in records:
        agents.update(r["agents_by_type"])
        reasons.update(s["reason"] for s in r["skipped"])
    found, written = sum(r["found"] for r in records), sum(r["count"] for r in records)
    manifest = {
        "format": MANIFEST_FORMAT, "schema_version": first["schema_version"], "codec": first["codec"],
        "dataset": first["dataset"], "split": first["split"], "converter": first["converter"],
        **({"card": first["card"]} if first.get("card") else {}), "complete": True, "shards_planned": len(records),
        "counts": {"found": found, "written": written, "skipped": found - written},
        "skip_reasons": dict(sorted(reasons.items())), "tracks": _tracks(records),
        "agents_by_type": dict(sorted(agents.items())),
        "shards": [chosen[i][1] for i in sorted(chosen)],
    }
    skipped = [json.dumps({**s, "shard": r["shard"]}) for r in records for s in r["skipped"]]
    atomic_write(folder / SKIPPED_NAME, "".join(line + "\n" for line in skipped).encode())
    atomic_write(manifest_path, json.dumps(manifest, indent=2).encode())
    return manifest_path, manifest
