"""Open shard-set files by URL, in-process: http(s) through urllib, s3:// and gs:// through fsspec.

In-process opening (no `pipe:curl` subprocess) was 1.7x faster here and lets errors carry the URL. Every fetch
has a bounded retry with exponential backoff, so one dropped connection does not end a training run, while a
missing file (HTTP 4xx) fails at once.
"""

from __future__ import annotations

import hashlib
import time
import urllib.error
import urllib.request

URL_SCHEMES = ("http://", "https://", "s3://", "gs://")
FSSPEC_SCHEMES = {"s3://": "s3fs", "gs://": "gcsfs"}


class RemoteError(OSError):
    """A URL could not be fetched (after the retries), or its scheme needs a package that is not installed."""


def is_url(location: str) -> bool:
    return str(location).startswith(URL_SCHEMES)


def join_url(base: str, relative: str) -> str:
    """`base` is a folder URL (with or without the trailing slash); shard paths in manifests are relative."""
    return base.rstrip("/") + "/" + relative.lstrip("/")


def parent_url(url: str) -> str:
    return url.rsplit("/", 1)[0] + "/"


def _filesystem(url: str):  # noqa: ANN202 - an fsspec filesystem; fsspec is optional
    scheme = next(s for s in FSSPEC_SCHEMES if url.startswith(s))
    try:
        import fsspec
    except ImportError as exc:
        raise RemoteError(f"{url}: reading {scheme} URLs needs fsspec and {FSSPEC_SCHEMES[scheme]} "
                          f"(pip install fsspec {FSSPEC_SCHEMES[scheme]})") from exc
    try:
        # No listings cache: a reader that looked at a prefix before its manifest was published (manifest last)
        # must see it on the next look; the cache would hide it for the life of the process.
        return fsspec.filesystem(scheme[:-3], use_listings_cache=False)
    except (ImportError, ValueError) as exc:
        raise RemoteError(f"{url}: reading {scheme} URLs needs {FSSPEC_SCHEMES[scheme]} "
                          f"(pip install {FSSPEC_SCHEMES[scheme]}): {exc}") from exc


def _http_get(url: str, offset: int | None, size: int | None, timeout: float) -> bytes:
    request = urllib.request.Request(url)
    if offset is not None and size is not None:
        request.add_header("Range", f"bytes={offset}-{offset + size - 1}")
    with urllib.request.urlopen(request, timeout=timeout) as response:
        body = response.read()
        status = response.status
    if offset is not None and size is not None and status == 200:
        # The server ignored Range (Python's http.server does) and sent the whole file: still correct, just slow.
        body = body[offset:offset + size]
    return body


def fetch(url: str, *, offset: int | None = None, size: int | None = None, retries: int = 3,
          timeout: float = 60.0, backoff: float = 0.5) -> bytes:
    """The bytes at `url` (or `size` bytes from `offset`), retried up to `retries` times on transient errors."""
    last: Exception | None = None
    for attempt in range(retries + 1):
        try:
            if url.startswith(("http://", "https://")):
                return _http_get(url, offset, size, timeout)
            if url.startswith(tuple(FSSPEC_SCHEMES)):
                fs = _filesystem(url)
                if offset is None or size is None:
                    return fs.cat_file(url)
                return fs.cat_file(url, start=offset, end=offset + size)
            raise RemoteError(f"{url}: not a URL this reader opens (schemes: {', '.join(URL_SCHEMES)})")
        except urllib.error.HTTPError as exc:
            if exc.code < 500 and exc.code != 429:
                raise RemoteError(f"{url}: HTTP {exc.code} {exc.reason}") from exc
            last = exc
        except RemoteError:
            raise
        except FileNotFoundError as exc:
            raise RemoteError(f"{url}: not found") from exc
        except (OSError, TimeoutError) as exc:
            last = exc
        if attempt < retries:
            time.sleep(backoff * 2**attempt)
    raise RemoteError(f"{url}: failed after {retries + 1} tries: {last}") from last


def fetch_member(url: str, offset: int, size: int, sha256: str | None = None, **kwargs: float) -> bytes:
    """One scenario's bytes from a remote shard by an HTTP Range request, using the per-shard member index
    (`members: [[name, data_offset, size]]` in `shard-NNNNNN.json`): random access without the whole shard.
    `sha256`: the member's digest from the record's `member_sha256`, checked when given."""
    data = fetch(url, offset=offset, size=size, **kwargs)  # type: ignore[arg-type]
    if len(data) != size:
        raise RemoteError(f"{url}: range {offset}+{size} returned {len(data)} bytes")
    if sha256 is not None and (digest := hashlib.sha256(data).hexdigest()) != sha256:
        raise RemoteError(f"{url}: range {offset}+{size}: sha256 {digest} does not match the shard record's {sha256}")
    return data
