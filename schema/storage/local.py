"""Shard sets on a local (or mounted) file system."""

from __future__ import annotations

import mmap
from pathlib import Path

from smartpretrain.schema.manifest import find_manifests, load_manifest
from smartpretrain.schema.storage.base import Storage


class LocalStorage(Storage):
    """Paths; reads may be memory maps, folders can be listed and searched for manifests."""

    def read(self, location: str, *, mapped: bool = False) -> bytes | mmap.mmap:
        path = Path(location)
        if mapped and path.stat().st_size > 0:
            with open(path, "rb") as f:
                return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        return path.read_bytes()

    def read_range(self, location: str, offset: int, size: int) -> bytes:
        with open(location, "rb") as f:
            f.seek(offset)
            return f.read(size)

    def find_manifests(self, spec: str) -> list[str]:
        return [str(path) for path in find_manifests(Path(spec))]

    def join(self, folder: str, relative: str) -> str:
        return str(Path(folder) / relative)

    def folder(self, location: str) -> str:
        return str(Path(location).parent)

    def list_names(self, folder: str, suffix: str) -> list[str] | None:
        return sorted(path.name for path in Path(folder).glob(f"*{suffix}"))

    def load_manifest(self, location: str) -> dict:
        return load_manifest(Path(location))
