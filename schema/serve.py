"""`sp-shards serve`: a small threaded HTTP server for a quick local share of a shard tree.

Python's http.server ignores Range, serves directory listings and follows `..` only as far as its path cleaning
goes; readers here need byte ranges (one scenario through the member-offset index), so this server does exactly
what SERVING.md asks of nginx: GET/HEAD of plain files under one root, single byte ranges (206, Content-Range, 416
when unsatisfiable; a range unit other than `bytes` is ignored, as RFC 9110 says), immutable caching for shards
and records, revalidation for manifests. `GET /` and `/index.json` answer the root index (catalog.py): the root's
own `index.json` file where there is one, else one made from the tree at each request, so a consumer handed the
bare URL can see which sets are there.

Limits (SERVING.md, "Quick local share"): a request target longer than MAX_TARGET_CHARS is answered 414; a
connection silent for `idle_timeout` seconds (waiting for a request, or for the client to take bytes) is closed, so
idle and half-open connections do not hold a thread each; a client that goes away mid-answer is one log line (none
with `quiet`), never a traceback. For production use nginx or an object store (SERVING.md).
"""

from __future__ import annotations

import errno
import http.server
import posixpath
import re
import sys
import urllib.parse
from pathlib import Path

from smartpretrain.schema.catalog import INDEX_NAME, build_index, index_bytes

CHUNK = 1 << 20
IMMUTABLE = "public, max-age=31536000, immutable"
REVALIDATE = "no-cache"
MAX_TARGET_CHARS = 2048  # shard paths, even versioned ones, are ~100 characters; nginx's default limit is ~8 KiB
DEFAULT_IDLE_TIMEOUT_S = 60.0
GONE_CLIENT = (ConnectionError, TimeoutError)  # a client that closed, reset or stopped reading
_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$", re.I)
TYPES = {".tar": "application/x-tar", ".json": "application/json", ".jsonl": "application/x-ndjson",
         ".md": "text/markdown; charset=utf-8", ".png": "image/png"}


def cache_control(name: str) -> str:
    """Shards and their records never change under a versioned path; manifests are the entry point and may."""
    if name.endswith(".tar") or re.fullmatch(r"shard-\d+\.json", name):
        return IMMUTABLE
    return REVALIDATE


def range_unit(header: str) -> str:
    """The unit of a Range header (`bytes=0-9` -> `bytes`), lower-cased (units are case-insensitive)."""
    return header.partition("=")[0].strip().lower()


def parse_range(header: str, size: int) -> tuple[int, int] | None:
    """`bytes=a-b`, `bytes=a-`, `bytes=-n` -> inclusive (start, end); None when unsatisfiable or malformed.

    Several ranges (`a-b,c-d`) are answered with the whole file by the caller, which RFC 9110 allows."""
    match = _RANGE.match(header.strip())
    if not match or (not match.group(1) and not match.group(2)):
        return None
    first, last = match.group(1), match.group(2)
    if not first:  # suffix: the last n bytes
        n = int(last)
        return (max(0, size - n), size - 1) if n > 0 and size > 0 else None
    start = int(first)
    end = min(int(last), size - 1) if last else size - 1
    if start >= size or start > end:
        return None
    return start, end


class TargetTooLong(Exception):
    """A request path the filesystem cannot name (answered 414)."""


class ShardRequestHandler(http.server.BaseHTTPRequestHandler):
    """GET/HEAD of files under `root`; no listings, nothing outside the root (symlinks included)."""

    root: Path = Path(".")
    quiet: bool = True
    server_version = "sp-shards"
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: object) -> None:
        if not self.quiet:
            super().log_message(format, *args)

    def handle_one_request(self) -> None:
        """One request; a client that goes away (or stops reading for `timeout` seconds) ends its connection with
        one log line instead of a traceback."""
        try:
            super().handle_one_request()
        except GONE_CLIENT as exc:
            self.close_connection = True
            self.log_message("client gone during %r: %s", getattr(self, "requestline", ""),
                             getattr(exc, "strerror", None) or type(exc).__name__)

    def _resolve(self) -> Path | None:
        path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
        if path == "/":
            path = "/" + INDEX_NAME  # the root answers its index (the root's own file here)
        if "\x00" in path:
            return None
        parts = [p for p in posixpath.normpath("/" + path).split("/") if p]
        if any(p in ("..", ".") or p.startswith(".") for p in parts):
            return None  # also hides temp files (".shard-000000.tar.tmp-…") of a writer in progress
        try:
            candidate = (self.root.joinpath(*parts)).resolve()
            root = self.root.resolve()
            if candidate != root and root not in candidate.parents:
                return None
            return candidate if candidate.is_file() else None
        except OSError as exc:  # a name the filesystem cannot hold (ENAMETOOLONG), a loop of symlinks, ...
            if exc.errno == errno.ENAMETOOLONG:
                raise TargetTooLong from exc
            return None

    def _error(self, code: int, extra: dict[str, str] | None = None) -> None:
        body = f"{code} {http.HTTPStatus(code).phrase}\n".encode()
        self.send_response(code)
        for key, value in (extra or {}).items():
            self.send_header(key, value)
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_HEAD(self) -> None:
        self._serve(send_body=False)

    def do_GET(self) -> None:
        self._serve(send_body=True)

    def _index_request(self) -> bool:
        path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
        return path in ("/", "/" + INDEX_NAME) and not (self.root / INDEX_NAME).is_file()

    def _send_generated_index(self, send_body: bool) -> None:
        """The index of the tree as it is now (manifests the reader cannot open are left out)."""
        body = index_bytes(build_index(self.root)[0])
        self.send_response(200)
        self.send_header("Content-Type", TYPES[".json"])
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", REVALIDATE)
        self.end_headers()
        if send_body:
            self.wfile.write(body)

    def _serve(self, send_body: bool) -> None:
        if len(self.path) > MAX_TARGET_CHARS:
            self.close_connection = True
            return self._error(414)
        if self._index_request():
            return self._send_generated_index(send_body)
        try:
            path = self._resolve()
        except TargetTooLong:
            return self._error(414)
        if path is None:
            return self._error(404)
        size = path.stat().st_size
        start, end, status = 0, size - 1, 200
        header = self.headers.get("Range")
        if header and "," not in header and range_unit(header) == "bytes":  # other units: ignored (RFC 9110)
            span = parse_range(header, size)
            if span is None:
                return self._error(416, {"Content-Range": f"bytes */{size}", "Accept-Ranges": "bytes"})
            (start, end), status = span, 206
        length = end - start + 1 if size else 0
        self.send_response(status)
        self.send_header("Content-Type", TYPES.get(path.suffix, "application/octet-stream"))
        self.send_header("Content-Length", str(length))
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Cache-Control", cache_control(path.name))
        self.send_header("Last-Modified", self.date_time_string(int(path.stat().st_mtime)))
        if status == 206:
            self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.end_headers()
        if not send_body or not length:
            return
        with open(path, "rb") as f:
            f.seek(start)
            left = length
            while left:
                chunk = f.read(min(CHUNK, left))
                if not chunk:
                    break
                self.wfile.write(chunk)
                left -= len(chunk)


class ShardServer(http.server.ThreadingHTTPServer):
    """One thread per connection; a connection error that escapes a handler is one line, not a traceback."""

    daemon_threads = True
    quiet = True
    request_queue_size = 128  # socketserver's 5 turns a burst of clients into refused or stalled connections

    def handle_error(self, request: object, client_address: tuple) -> None:
        exc = sys.exc_info()[1]
        if isinstance(exc, GONE_CLIENT):
            if not self.quiet:
                sys.stderr.write(f"{client_address[0]}:{client_address[1]}: client gone ({exc})\n")
            return
        super().handle_error(request, client_address)  # a bug of this server: its traceback


def make_server(root: Path, host: str = "127.0.0.1", port: int = 0, quiet: bool = True,
                idle_timeout: float = DEFAULT_IDLE_TIMEOUT_S) -> http.server.ThreadingHTTPServer:
    """A bound, not yet serving, server for `root` (port 0: any free port; see `server_address`); a connection
    silent for `idle_timeout` seconds is closed."""
    root = Path(root)
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    if not idle_timeout > 0:
        raise ValueError(f"idle timeout must be > 0 seconds, got {idle_timeout}")
    handler = type("BoundShardHandler", (ShardRequestHandler,), {"root": root, "quiet": quiet,
                                                                 "timeout": float(idle_timeout)})
    server = ShardServer((host, port), handler)
    server.quiet = quiet
    return server


def serve_until_interrupted(server: http.server.ThreadingHTTPServer) -> None:
    """Serve until Ctrl-C, then release the port."""
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()

