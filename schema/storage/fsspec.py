"""Shard sets in object stores through fsspec: `s3://` (s3fs, honours AWS_ENDPOINT_URL) and `gs://` (gcsfs).

s3fs retries a few errors itself, for about two seconds, then raises what its HTTP stack raised (aiohttp's
ClientPayloadError for a cut body, botocore's timeouts), which are not OSErrors. Every read here is retried again
inside the retry budget (retry.py), whatever the stack's error type; a missing object or a refused permission
fails at once.
"""

from __future__ import annotations

import http.client
import sys
from collections.abc import Callable
from typing import Any

from smartpretrain.schema.catalog import INDEX_NAME
from smartpretrain.schema.manifest import MANIFEST_NAME, ManifestError
from smartpretrain.schema.storage.base import RemoteError, Storage
from smartpretrain.schema.storage.retry import (
    DEFAULT_READ_TIMEOUT_S,
    FIRST_BACKOFF_S,
    READ_TIMEOUT_ENV,
    RetryPolicy,
    env_seconds,
    with_retries,
)
from smartpretrain.schema.storage.urls import join_url, parent_url

PACKAGES = {"s3://": "s3fs", "gs://": "gcsfs"}  # scheme -> the fsspec implementation it needs
# Transport errors of the HTTP stacks under s3fs and gcsfs, by module: looked up only once that module is loaded
# (by the store's package), so this reader never imports them itself.
STACK_ERRORS = {"aiohttp": ("ClientError",),
                "botocore.exceptions": ("HTTPClientError", "ConnectionError", "IncompleteReadError",
                                        "ResponseParserError"),
                "urllib3.exceptions": ("HTTPError",)}


def transport_errors() -> tuple[type[BaseException], ...]:
    """What a read from an object store may raise when the network fails (retried)."""
    found: list[type[BaseException]] = [OSError, http.client.HTTPException]
    for module_name, names in STACK_ERRORS.items():
        module = sys.modules.get(module_name)
        found.extend(getattr(module, name) for name in names if module is not None and hasattr(module, name))
    return tuple(found)


def describe_store_error(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class FsspecStorage(Storage):
    """Object-store URLs; a prefix is searched for manifests (listing needs e.g. `s3:ListBucket`).

    `timeout` (default `SP_READ_TIMEOUT_S`): s3's connect and read timeout; `budget_s` (default
    `SP_RETRY_BUDGET_S`): seconds of retrying after a read first fails; `retries`: also cap the number of retries.
    """

    def __init__(self, *, retries: int | None = None, backoff: float = FIRST_BACKOFF_S, budget_s: float | None = None,
                 timeout: float | None = None) -> None:
        self.policy = RetryPolicy.from_env(budget_s, backoff, retries)
        self.timeout = (env_seconds(READ_TIMEOUT_ENV, DEFAULT_READ_TIMEOUT_S, positive=True) if timeout is None
                        else float(timeout))
        self.retries, self.backoff = retries, backoff

    def read(self, location: str, *, mapped: bool = False) -> bytes:
        return self._retried(location, lambda fs: fs.cat_file(location))

    def read_range(self, location: str, offset: int, size: int) -> bytes:
        return self._retried(location, lambda fs: fs.cat_file(location, start=offset, end=offset + size))

    def _retried(self, location: str, read: Callable[[Any], bytes]) -> bytes:
        fs = filesystem(location, self.timeout)  # outside the retries: a missing package is not a passing fault

        def attempt() -> bytes:
            try:
                return read(fs)
            except PermissionError as exc:  # S3's 403: who may not read will not be let in by asking again
                raise RemoteError(f"{location}: access denied ({exc})") from exc

        return with_retries(location, attempt, self.policy, transport_errors(), describe_store_error)

    def find_manifests(self, spec: str) -> list[str]:
        if spec.endswith(".json"):
            return [spec]
        fs = filesystem(spec, self.timeout)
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
        fs = filesystem(spec, self.timeout)  # outside the try: a missing package is not a passing fault
        try:  # a plain read (no `exists`: s3fs answers that for a missing key by listing its prefix)
            return location, fs.cat_file(location)
        except (FileNotFoundError, PermissionError):  # S3 says 403 for a missing key to who may not list
            return None
        except transport_errors():
            return location, self.read(location)  # a passing fault: the read with retries

    def join(self, folder: str, relative: str) -> str:
        return join_url(folder, relative)

    def folder(self, location: str) -> str:
        return parent_url(location)


def filesystem(url: str, timeout: float = DEFAULT_READ_TIMEOUT_S) -> Any:  # fsspec is an optional dependency
    """The fsspec filesystem for `url`'s scheme (s3: with `timeout` as its connect and read timeout), or a
    RemoteError saying which package to install."""
    scheme = next(s for s in PACKAGES if url.startswith(s))
    try:
        import fsspec
    except ImportError as exc:
        raise RemoteError(f"{url}: reading {scheme} URLs needs fsspec and {PACKAGES[scheme]} "
                          f"(pip install 'smartpretrain[{scheme[:-3]}]')") from exc
    try:
        # No listings cache: a reader that looked at a prefix before its manifest was published (manifest last)
        # must see it on the next look; the cache would hide it for the life of the process.
        options: dict[str, Any] = {"use_listings_cache": False}
        if scheme == "s3://":
            options["config_kwargs"] = {"connect_timeout": timeout, "read_timeout": timeout}
        return fsspec.filesystem(scheme[:-3], **options)
    except (ImportError, ValueError) as exc:
        raise RemoteError(f"{url}: reading {scheme} URLs needs {PACKAGES[scheme]} "
                          f"(pip install 'smartpretrain[{scheme[:-3]}]'): {exc}") from exc
