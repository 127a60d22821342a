"""The shard-set manifest: the entry point a reader opens first (schema version, codec, shards, counts)."""

from __future__ import annotations

import json
from pathlib import Path

from smartpretrain.schema.scenario import SCHEMA_VERSION
from smartpretrain.schema.versioning import check_compatible

MANIFEST_NAME = "manifest.json"
SKIPPED_NAME = "skipped.jsonl"
MANIFEST_FORMAT = "smartpretrain.shards"
MEMBER_SUFFIX = ".scenario.msgpack"


class ManifestError(ValueError):
    """A manifest is missing, malformed, or does not describe its shards."""


def member_name(key: str) -> str:
    """Tar member name of a sample: webdataset sees key `key` and field `scenario.msgpack`."""
    return key + MEMBER_SUFFIX


def find_manifests(path: Path) -> list[Path]:
    """A manifest file, a shard-set folder, or any folder above shard sets -> their manifests, sorted."""
    path = Path(path)
    if path.is_file():
        return [path]
    if (path / MANIFEST_NAME).is_file():
        return [path / MANIFEST_NAME]
    found = sorted(path.rglob(MANIFEST_NAME)) if path.is_dir() else []
    if not found:
        raise ManifestError(f"no {MANIFEST_NAME} at or under {path}")
    return found


def load_manifest(path: Path) -> dict:
    """Read and check a manifest (format name, schema major version)."""
    try:
        manifest = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise ManifestError(f"{path}: no such manifest") from exc
    except ValueError as exc:
        raise ManifestError(f"{path}: not JSON ({exc})") from exc
    return check_manifest(manifest, str(path))


def check_manifest(manifest: object, where: str) -> dict:
    """Format name, schema major version and required keys; `where` names the file or URL in errors."""
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"{where}: not a {MANIFEST_FORMAT} manifest")
    check_compatible(str(manifest.get("schema_version")), SCHEMA_VERSION)
    for key in ("shards", "counts", "codec", "dataset", "split"):
        if key not in manifest:
            raise ManifestError(f"{where}: manifest lacks {key!r}")
    return manifest
