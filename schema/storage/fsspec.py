"""Shard sets in object stores through fsspec: `s3://` (s3fs, honours AWS_ENDPOINT_URL) and `gs://` (gcsfs)."""

from __future__ import annotations

from typing import Any

from smartpretrain.schema.catalog import INDEX_NAME
from smartpretrain.schema.manifest import MANIFEST_NAME, ManifestError
from smartpretrain.schema.storage.base import RemoteError, Storage, with_retries
from smartpretrain.schema.storage.urls import join_url, parent_url

PACKAGES = {"s3://": "s3fs", "gs://": "gcsfs"}  # scheme -> the fsspec implementation it needs


class FsspecStorage(Storage):
    """Object-store URLs; a prefix is searched for manifests (listing needs e.g. `s3:ListBucket`)."""

    def __init__(self, *, retries: int = 3, backoff: float = 0.5) -> None:
        self.retries, self.backoff = retries, backoff

    def read(self, location: str, *, mapped: bool = False) -> bytes:
        return with_retries(location, lambda: filesystem(location).cat_file(location), self.retries, self.backoff)

    def read_range(self, location: str, offset: int, size: int) -> bytes:
        return with_retries(location, lambda: filesystem(location).cat_file(location, start=offset, end=offset + size),
                            self.retries, self.backoff)

    def find_manifests(self, spec: str) -> list[str]:
        if spec.endswith(".json"):
            return [spec]
        fs = filesystem(spec)
        base = spec.rstrip("/")
        scheme = spec.split("://", 1)[0] + "://"
        if fs.exists(base + "/" + MANIFEST_NAME):
            return [base + "/" + MANIFEST_NAME]
        found = sorted(p if "://" in p else scheme + p for p in fs.glob(base + "/**/" + MANIFEST_NAME))
        if not found:
            raise ManifestError(f"no {MANIFEST_NAME} at or under {spec}")
        return found

    def read_index(self, spec: str) -> tuple[str, bytes] | None:
        """A prefix is asked for its `index.json` before it is listed (listing needs `s3:ListBucket`, reading the
        index does not)."""
        if spec.endswith(".json"):
            return super().read_index(spec)
        location = spec.rstrip("/") + "/" + INDEX_NAME
        fs = filesystem(spec)  # outside the try: a missing package is not a passing fault
        try:  # a plain read (no `exists`: s3fs answers that for a missing key by listing its prefix)
            return location, fs.cat_file(location)
        except (FileNotFoundError, PermissionError):  # S3 says 403 for a missing key to who may not list
            return None
        except OSError:
            return location, self.read(location)  # a passing fault: the read with retries

    def join(self, folder: str, relative: str) -> str:
        return join_url(folder, relative)

    def folder(self, location: str) -> str:
        return parent_url(location)


def filesystem(url: str) -> Any:  # an fsspec filesystem; fsspec is an optional dependency
    """The fsspec filesystem for `url`'s scheme, or a RemoteError saying which package to install."""
    scheme = next(s for s in PACKAGES if url.startswith(s))
    try:
        import fsspec
    except ImportError as exc:
        raise RemoteError(f"{url}: reading {scheme} URLs needs fsspec and {PACKAGES[scheme]} "
                          f"(pip install 'smartpretrain[{scheme[:-3]}]')") from exc
    try:
        # No listings cache: a reader that looked at a prefix before its manifest was published (manifest last)
        # must see it on the next look; the cache would hide it for the life of the process.
        return fsspec.filesystem(scheme[:-3], use_listings_cache=False)
    except (ImportError, ValueError) as exc:
        raise RemoteError(f"{url}: reading {scheme} URLs needs {PACKAGES[scheme]} "
                          f"(pip install 'smartpretrain[{scheme[:-3]}]'): {exc}") from exc
