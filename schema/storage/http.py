"""Shard sets over HTTP(S), in-process through urllib: whole files and Range requests, with bounded retries.

In-process reading (no `pipe:curl` subprocess) is faster (bench/README.md, "Figures behind the code") and lets
errors carry the URL. A server error
or a dropped connection is retried with exponential backoff, so one hiccup does not end a training run; a missing
file (HTTP 4xx) fails at once.
"""

from __future__ import annotations

import urllib.error
import urllib.request

from smartpretrain.schema.catalog import INDEX_NAME
from smartpretrain.schema.manifest import MANIFEST_NAME
from smartpretrain.schema.storage.base import RemoteError, RemoteFileNotFound, Storage, with_retries
from smartpretrain.schema.storage.urls import join_url, parent_url

GONE = (404, 410)  # statuses that say the file is not there
# What a folder without an index answers for `<folder>/index.json`: not found, or (S3 and other stores that do not
# let anonymous readers tell a missing key from a forbidden one) unauthorised or forbidden.
NO_INDEX = (*GONE, 401, 403)


class HttpStorage(Storage):
    """`http://` and `https://` locations; a folder URL cannot be listed, so it must hold `manifest.json` itself."""

    def __init__(self, *, retries: int = 3, timeout: float = 60.0, backoff: float = 0.5) -> None:
        self.retries, self.timeout, self.backoff = retries, timeout, backoff

    def read(self, location: str, *, mapped: bool = False) -> bytes:
        return self._get(location, None, None)

    def read_range(self, location: str, offset: int, size: int) -> bytes:
        return self._get(location, offset, size)

    def find_manifests(self, spec: str) -> list[str]:
        return [spec] if spec.endswith(".json") else [join_url(spec, MANIFEST_NAME)]

    def read_index(self, spec: str) -> tuple[str, bytes] | None:
        """A folder URL is asked for its `index.json` first (one request; a set folder answers 404 and is then
        read through its manifest)."""
        if spec.endswith(".json"):
            return super().read_index(spec)
        location = join_url(spec, INDEX_NAME)
        try:
            return location, self.read(location)
        except RemoteError as exc:
            if isinstance(exc, RemoteFileNotFound) or getattr(exc.__cause__, "code", None) in NO_INDEX:
                return None
            raise

    def join(self, folder: str, relative: str) -> str:
        return join_url(folder, relative)

    def folder(self, location: str) -> str:
        return parent_url(location)

    def _get(self, url: str, offset: int | None, size: int | None) -> bytes:
        def attempt() -> bytes:
            request = urllib.request.Request(url)
            if offset is not None and size is not None:
                request.add_header("Range", f"bytes={offset}-{offset + size - 1}")
            try:
                with urllib.request.urlopen(request, timeout=self.timeout) as response:
                    body, status = response.read(), response.status
            except urllib.error.HTTPError as exc:
                if exc.code in GONE:
                    raise RemoteFileNotFound(f"{url}: HTTP {exc.code} {exc.reason}") from exc
                if exc.code < 500 and exc.code != 429:
                    raise RemoteError(f"{url}: HTTP {exc.code} {exc.reason}") from exc
                raise  # a server error: retried
            if offset is not None and size is not None and status == 200:
                # The server ignored Range (Python's http.server does) and sent the whole file: correct, just slow.
                body = body[offset:offset + size]
            return body

        return with_retries(url, attempt, self.retries, self.backoff)
