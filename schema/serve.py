"""`sp-shards serve`: a small threaded HTTP server for a quick local share of a shard tree.

Python's http.server ignores Range, serves directory listings and follows `..` only as far as its path cleaning
goes; readers here need byte ranges (one scenario through the member-offset index), so this server does exactly
what SERVING.md asks of nginx: GET/HEAD of plain files under one root, single byte ranges (206, Content-Range, 416
when unsatisfiable), immutable caching for shards and records, revalidation for manifests. `GET /` and
`/index.json` answer the root index (catalog.py): the root's own `index.json` file where there is one, else one
made from the tree at each request, so a consumer handed the bare URL can see which sets are there. For
production use nginx or an object store (SERVING.md).
"""

from __future__ import annotations

import http.server
import posixpath
import re
import urllib.parse
from pathlib import Path

from smartpretrain.schema.catalog import INDEX_NAME, build_index, index_bytes

CHUNK = 1 << 20
IMMUTABLE = "public, max-age=31536000, immutable"
REVALIDATE = "no-cache"
_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")
TYPES = {".tar": "application/x-tar", ".json": "application/json", ".jsonl": "application/x-ndjson",
         ".md": "text/markdown; charset=utf-8", ".png": "image/png"}


def cache_control(name: str) -> str:
    """Shards and their records never change under a versioned path; manifests are the entry point and may."""
    if name.endswith(".tar") or re.fullmatch(r"shard-\d+\.json", name):
        return IMMUTABLE
    return REVALIDATE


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


class ShardRequestHandler(http.server.BaseHTTPRequestHandler):
    """GET/HEAD of files under `root`; no listings, nothing outside the root (symlinks included)."""

    root: Path = Path(".")
    quiet: bool = True
    server_version = "sp-shards"
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: object) -> None:
        if not self.quiet:
            super().log_message(format, *args)

    def _resolve(self) -> Path | None:
        path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
        if path == "/":
            path = "/" + INDEX_NAME  # the root answers its index (the root's own file here)
        if "\x00" in path:
            return None
        parts = [p for p in posixpath.normpath("/" + path).split("/") if p]
        if any(p in ("..", ".") or p.startswith(".") for p in parts):
            return None  # also hides temp files (".shard-000000.tar.tmp-…") of a writer in progress
        candidate = (self.root.joinpath(*parts)).resolve()
        root = self.root.resolve()
        if candidate != root and root not in candidate.parents:
            return None
        return candidate if candidate.is_file() else None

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
        if self._index_request():
            return self._send_generated_index(send_body)
        path = self._resolve()
        if path is None:
            return self._error(404)
        size = path.stat().st_size
        start, end, status = 0, size - 1, 200
        header = self.headers.get("Range")
        if header and "," not in header:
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


def make_server(root: Path, host: str = "127.0.0.1", port: int = 0, quiet: bool = True
                ) -> http.server.ThreadingHTTPServer:
    """A bound, not yet serving, server for `root` (port 0: any free port; see `server_address`)."""
    root = Path(root)
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    handler = type("BoundShardHandler", (ShardRequestHandler,), {"root": root, "quiet": quiet})
    server = http.server.ThreadingHTTPServer((host, port), handler)
    server.daemon_threads = True
    return server


def serve_until_interrupted(server: http.server.ThreadingHTTPServer) -> None:
    """Serve until Ctrl-C, then release the port."""
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()

