"""Where shard-set files are read from: one backend per URL scheme (base.py says what a backend does).

A location with no scheme of the table below is a local path. Add a scheme by writing a Storage and listing it here.
"""

from __future__ import annotations

from smartpretrain.schema.storage.base import RemoteError, RemoteFileNotFound, Storage
from smartpretrain.schema.storage.fsspec import FsspecStorage
from smartpretrain.schema.storage.http import HttpStorage
from smartpretrain.schema.storage.local import LocalStorage

BACKENDS: dict[str, type[Storage]] = {"http://": HttpStorage, "https://": HttpStorage, "s3://": FsspecStorage,
                                      "gs://": FsspecStorage}


def is_url(location: str) -> bool:
    """Whether `location` names a remote file by one of the schemes above (else it is a local path)."""
    return str(location).startswith(tuple(BACKENDS))


def storage_for(location: str) -> Storage:
    """The backend that reads `location` (with its default retries, for remote ones)."""
    for scheme, backend in BACKENDS.items():
        if str(location).startswith(scheme):
            return backend()
    return LocalStorage()


__all__ = ["BACKENDS", "FsspecStorage", "HttpStorage", "LocalStorage", "RemoteError", "RemoteFileNotFound", "Storage",
           "is_url", "storage_for"]
