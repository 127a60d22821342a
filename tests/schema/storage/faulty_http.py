"""A real HTTP server that misbehaves on purpose (a helper module for the transport tests): it serves a folder as
`sp-shards serve` does, except that the first GETs of chosen files meet a planned fault.

Faults: `truncate` (Content-Length says all, half is sent, then the connection closes), `stall` (the headers, then
silence until the test ends), `stall-half` (the headers and half the body, then silence), `reset` (the connection
is reset before any answer), `503` (Service Unavailable).
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from smartpretrain.schema.serve import ShardRequestHandler, make_server


@dataclass
class Plan:
    """Which faults the GETs of a file meet, in order (by the end of the path); what was done, per file."""

    faults: dict[str, list[str]]
    done: list[tuple[str, str]] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)
    release: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def next_fault(self, path: str) -> str | None:
        with self.lock:
            self.requests.append(path)
            for suffix, faults in self.faults.items():
                if path.endswith(suffix) and faults:
                    fault = faults[0] if faults[0].endswith("*") else faults.pop(0)  # "x*": always
                    self.done.append((suffix, fault.rstrip("*")))
                    return fault.rstrip("*")
        return None


class FaultyHandler(ShardRequestHandler):
    plan: Plan

    def do_GET(self) -> None:
        fault = self.plan.next_fault(self.path.split("?")[0])
        if fault is None:
            return super().do_GET()
        if fault == "reset":
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.connection.close()
            self.close_connection = True
            return
        if fault == "503":
            return self._error(503)
        path = self._resolve()
        assert path is not None, self.path
        data = path.read_bytes()
        header = self.headers.get("Range")
        if header:
            first, last = (int(v) for v in header.removeprefix("bytes=").split("-"))
            data = data[first:last + 1]
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {first}-{last}/{path.stat().st_size}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.flush()
        if fault == "stall":
            self.plan.release.wait(60)
        elif fault == "stall-half":
            self.wfile.write(data[: len(data) // 2])
            self.wfile.flush()
            self.plan.release.wait(60)
        else:  # truncate
            self.wfile.write(data[: len(data) // 2])
            self.wfile.flush()
        self.close_connection = True


@contextlib.contextmanager
def faulty_server(root: Path, faults: dict[str, list[str]]) -> Iterator[tuple[str, Plan]]:
    """(base URL, plan) of a server for `root` whose GETs meet `faults` (module docstring)."""
    plan = Plan({suffix: list(planned) for suffix, planned in faults.items()})
    server = make_server(root)
    server.RequestHandlerClass = type("Faulty", (FaultyHandler,), {"root": Path(root), "quiet": True, "plan": plan})
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/", plan
    finally:
        plan.release.set()
        server.shutdown()
        server.server_close()


def dead_url() -> str:
    """A URL where nothing listens (a port bound and closed again: connections are refused)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/"
