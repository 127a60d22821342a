"""What a shard-set storage backend does, and the errors a remote read raises.

A shard set is a folder of files (manifest, shards, shard records, skip list) named by a location: a local path or
a URL. A backend only moves bytes: whole files, byte ranges, and where the manifests at or under a location are.
Everything a reader checks (sizes, sha256s, counts) happens above it, in ShardSet, the same for every backend.
"""

from __future__ import annotations

import json
import mmap
from abc import ABC, abstractmethod
from typing import Protocol

from smartpretrain.schema.catalog import INDEX_NAME
from smartpretrain.schema.manifest import ManifestError, check_manifest


class RemoteError(OSError):
    """A URL could not be read (after the retries: retry.py), its scheme needs a package that is not installed, or
    a retry setting is malformed."""


class RemoteFileNotFound(RemoteError, FileNotFoundError):
    """The server or store says there is no such file (HTTP 4xx, a missing object): retrying cannot help."""


class Sink(Protocol):
    """Where `Storage.read_into` puts a file's bytes as they arrive: `write` each piece in order (a piece may be a
    view of a buffer reused for the next one: use it during the call); `restart` before each try, which sends the
    file again from its first byte (what an earlier try wrote is to be dropped)."""

    def write(self, piece: bytes | memoryview) -> object: ...

    def restart(self) -> None: ...


class Storage(ABC):
    """Reads the files of shard sets at locations of one kind (local paths, or URLs of some schemes)."""

    @abstractmethod
    def read(self, location: str, *, mapped: bool = False) -> bytes | mmap.mmap:
        """A whole file; `mapped`: a read-only memory map where the backend can give one (local files), so a
        reader that decodes some members only touches their pages."""

    @abstractmethod
    def read_range(self, location: str, offset: int, size: int) -> bytes:
        """`size` bytes of a file from `offset` (an HTTP Range request where the file is remote)."""

    def read_into(self, location: str, sink: Sink) -> None:
        """The whole file into `sink`, piece by piece where the backend streams (HTTP), so a reader can check and
        store it as it arrives instead of holding it whole first; the same retries as `read`."""
        sink.restart()
        sink.write(self.read(location))

    @abstractmethod
    def find_manifests(self, spec: str) -> list[str]:
        """The manifest locations a user's `spec` names: a manifest, a set's folder, or a folder above sets (where
        the backend can list; an HTTP folder cannot be listed, so it must hold the manifest itself)."""

    @abstractmethod
    def join(self, folder: str, relative: str) -> str:
        """The location of `relative` (a path inside a manifest) in the set folder `folder`."""

    @abstractmethod
    def folder(self, location: str) -> str:
        """The set folder holding the file at `location`."""

    def read_index(self, spec: str) -> tuple[str, bytes] | None:
        """(location, bytes) of the root index (catalog.py) that `spec` names, or None when it names none: a spec
        ending in `index.json` names one; backends that can look for one in a folder (remote ones) do."""
        if spec.rstrip("/").rsplit("/", 1)[-1] == INDEX_NAME:
            return spec, bytes(self.read(spec))
        return None

    def list_names(self, folder: str, suffix: str) -> list[str] | None:
        """Names of the files in `folder` ending in `suffix`, or None where this backend cannot list."""
        return None

    def load_manifest(self, location: str) -> dict:
        """The checked manifest at `location`; errors name the URL and say why."""
        try:
            raw = self.read(location)
        except RemoteError as exc:
            raise ManifestError(f"{location}: no manifest ({exc})") from exc
        try:
            manifest = json.loads(raw)
        except ValueError as exc:
            raise ManifestError(f"{location}: not JSON ({exc})") from exc
        return check_manifest(manifest, location)
