"""Shard sets over HTTP(S), in-process through urllib: whole files and Range requests, every transport error retried.

In-process reading (no `pipe:curl` subprocess) is faster (bench/README.md, "Figures behind the code") and lets
errors carry the URL. A cut body, a reset or refused connection, a silent server (the read timeout), a 5xx or 429
answer are retried with backoff inside the retry budget (retry.py), so one hiccup does not end a training run; a
missing file (HTTP 4xx) fails at once.
"""

from __future__ import annotations

import http.client
import re
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import TypeVar

from smartpretrain.schema.catalog import INDEX_NAME
from smartpretrain.schema.manifest import MANIFEST_NAME
from smartpretrain.schema.storage.base import RemoteError, RemoteFileNotFound, Sink, Storage
from smartpretrain.schema.storage.http_body import stream_body
from smartpretrain.schema.storage.retry import (
    DEFAULT_READ_TIMEOUT_S,
    FIRST_BACKOFF_S,
    READ_TIMEOUT_ENV,
    RetryPolicy,
    env_seconds,
    with_retries,
)
from smartpretrain.schema.storage.urls import join_url, parent_url

GONE = (404, 410)  # statuses that say the file is not there
# What a folder without an index answers for `<folder>/index.json`: not found, or (S3 and other stores that do not
# let anonymous readers tell a missing key from a forbidden one) unauthorised or forbidden.
NO_INDEX = (*GONE, 401, 403)
TRANSIENT = (OSError, http.client.HTTPException)  # what the network does; RemoteError (also an OSError) is not
_CONTENT_RANGE = re.compile(r"^bytes (\d+)-(\d+)/")
STREAM_PIECE = 8 << 20  # bytes read (and hashed, and written) at a time by read_into: few GIL waits
T = TypeVar("T")


class HttpStorage(Storage):
    """`http://` and `https://` locations; a folder URL cannot be listed, so it must hold `manifest.json` itself.

    `timeout` (default `SP_READ_TIMEOUT_S`): seconds a connection may stay silent; `budget_s` (default
    `SP_RETRY_BUDGET_S`): seconds of retrying after a read first fails; `retries`: also cap the number of retries.
    """

    def __init__(self, *, retries: int | None = None, timeout: float | None = None, backoff: float = FIRST_BACKOFF_S,
                 budget_s: float | None = None) -> None:
        self.policy = RetryPolicy.from_env(budget_s, backoff, retries)
        self.timeout = (env_seconds(READ_TIMEOUT_ENV, DEFAULT_READ_TIMEOUT_S, positive=True) if timeout is None
                        else float(timeout))
        self.retries, self.backoff = retries, backoff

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

    def read_into(self, location: str, sink: Sink) -> None:
        """The body streamed into `sink` in STREAM_PIECE pieces (one buffer, reused): a 33 MB shard is checked and
        written as it arrives, never held whole, in few pieces (http_body.py). A body cut short is retried like
        `read`'s, from its first byte."""

        def consume(response: http.client.HTTPResponse, status: int, content_range: str) -> None:
            stream_body(response, sink, STREAM_PIECE, self.timeout, plain=location.startswith("http://"))

        self._request(location, None, None, consume, sink.restart)

    def _get(self, url: str, offset: int | None, size: int | None) -> bytes:
        ranged = offset is not None and size is not None

        def consume(response: http.client.HTTPResponse, status: int, content_range: str) -> bytes:
            body = response.read()
            if ranged and status == 206 and (match := _CONTENT_RANGE.match(content_range)):
                expected = int(match.group(2)) - int(match.group(1)) + 1
                if len(body) < expected:  # a body shorter than its own Content-Range: cut on the way
                    raise http.client.IncompleteRead(body, expected - len(body))
            if ranged and status == 200:
                # The server ignored Range (Python's http.server does) and sent the whole file: correct, just slow.
                body = body[offset:offset + size]
            return body

        return self._request(url, offset, size, consume)

    def _request(self, url: str, offset: int | None, size: int | None,
                 consume: Callable[[http.client.HTTPResponse, int, str], T], before: Callable[[], None] | None = None
                 ) -> T:
        """One GET (a Range of `size` bytes from `offset` when given) answered by `consume(response, status,
        Content-Range)`, every transport error retried inside the budget; `before` runs before each try."""
        ranged = offset is not None and size is not None

        def attempt() -> T:
            if before is not None:
                before()
            request = urllib.request.Request(url)
            if ranged:
                request.add_header("Range", f"bytes={offset}-{offset + size - 1}")
            try:
                with urllib.request.urlopen(request, timeout=self.timeout) as response:
                    return consume(response, response.status, response.headers.get("Content-Range", ""))
            except urllib.error.HTTPError as exc:
                if exc.code in GONE:
                    raise RemoteFileNotFound(f"{url}: HTTP {exc.code} {exc.reason}") from exc
                if exc.code < 500 and exc.code != 429:
                    raise RemoteError(f"{url}: HTTP {exc.code} {exc.reason}") from exc
                raise  # a server error: retried
            except (ValueError, http.client.InvalidURL) as exc:
                raise RemoteError(f"{url}: not a URL this reader can fetch ({exc})") from exc

        return with_retries(url, attempt, self.policy, TRANSIENT, lambda exc: describe_http_error(exc, self.timeout))


def describe_http_error(exc: BaseException, timeout: float) -> str:
    """What went wrong on the wire, in words (the URL is said by the caller)."""
    if isinstance(exc, http.client.IncompleteRead):
        return f"the body was cut after {len(exc.partial)} bytes, {exc.expected} more expected"
    if isinstance(exc, urllib.error.HTTPError):
        return f"HTTP {exc.code} {exc.reason}"
    reason = exc.reason if isinstance(exc, urllib.error.URLError) else exc
    if isinstance(reason, TimeoutError):
        return f"no data for {timeout:g} s (read timeout, {READ_TIMEOUT_ENV})"
    if isinstance(reason, http.client.RemoteDisconnected):
        return "the server closed the connection without answering"
    if isinstance(reason, ConnectionResetError):
        return "the connection was reset"
    if isinstance(reason, ConnectionRefusedError):
        return "connection refused"
    if isinstance(reason, OSError) and reason.strerror:
        return str(reason.strerror)
    return f"{type(reason).__name__}: {reason}"
