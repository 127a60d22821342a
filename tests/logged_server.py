"""A real HTTP server (`sp-shards serve`'s handler: Range requests, no listings) that logs every request, for tests
that must show which bytes a reader fetched: (path, Range header or None, body bytes sent)."""

from __future__ import annotations

import contextlib
import http.server
import threading
from collections.abc import Iterator
from pathlib import Path

from smartpretrain.schema.serve import ShardRequestHandler


class RequestLog:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.requests: list[tuple[str, str | None, int]] = []

    def add(self, path: str, byte_range: str | None, sent: int) -> None:
        with self.lock:
            self.requests.append((path, byte_range, sent))

    def clear(self) -> None:
        with self.lock:
            self.requests.clear()

    def shard_requests(self) -> list[tuple[str, str | None, int]]:
        """Requests for shards (`.tar`) and their records (`shard-*.json`)."""
        with self.lock:
            return [r for r in self.requests if r[0].endswith(".tar") or "/shard-" in r[0]]

    def shard_bytes(self) -> int:
        return sum(sent for path, _, sent in self.shard_requests() if path.endswith(".tar"))


class _CountingWriter:
    def __init__(self, raw, counter: list[int]) -> None:
        self.raw, self.counter = raw, counter

    def write(self, data: bytes) -> int:
        self.counter[0] += len(data)
        return self.raw.write(data)

    def __getattr__(self, name: str):
        return getattr(self.raw, name)


@contextlib.contextmanager
def logged_server(root: Path) -> Iterator[tuple[str, RequestLog]]:
    """Serve `root` on a free port; yields (base URL ending in "/", the request log)."""
    log = RequestLog()

    class Handler(ShardRequestHandler):
        def _serve(self, send_body: bool) -> None:
            counter = [0]
            raw = self.wfile
            self.wfile = _CountingWriter(raw, counter)
            try:
                super()._serve(send_body)
            finally:
                self.wfile = raw
                body = counter[0]  # headers are written through wfile too: count the body only, below
                log.add(self.path, self.headers.get("Range"), max(0, body - self._header_bytes))

        def end_headers(self) -> None:
            before = self.wfile.counter[0] if isinstance(self.wfile, _CountingWriter) else 0
            super().end_headers()
            after = self.wfile.counter[0] if isinstance(self.wfile, _CountingWriter) else 0
            self._header_bytes = after if after else before

    Handler.root = Path(root)
    Handler._header_bytes = 0
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/", log
    finally:
        server.shutdown()
        server.server_close()
