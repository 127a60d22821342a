"""`sp-shards serve` against hostile and careless clients, over real sockets: an 8,000-character path, a name the
filesystem cannot hold, clients that go away mid-answer, idle and half-open connections, a Range of another unit.
Each gets an answer (or a closed connection) and at most one quiet log line, never a traceback."""

from __future__ import annotations

import contextlib
import http.client
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from smartpretrain.schema.serve import MAX_TARGET_CHARS, make_server

BIG = 8 << 20  # bytes: more than the socket buffers hold, so a client that leaves finds the server mid-write


@pytest.fixture(scope="module")
def www(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("serve-limits")
    (root / "big.tar").write_bytes(bytes(range(256)) * (BIG // 256))
    (root / "small.json").write_bytes(b'{"format": "x"}\n' * 4)
    return root


@contextlib.contextmanager
def running(root: Path, **options) -> Iterator[tuple[str, int]]:
    server = make_server(root, **options)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_address[:2]
    finally:
        server.shutdown()
        server.server_close()


def get(address: tuple[str, int], path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
    connection = http.client.HTTPConnection(*address, timeout=10)
    connection.request("GET", path, headers=headers or {})
    response = connection.getresponse()
    body = response.read()
    connection.close()
    return response.status, {k.lower(): v for k, v in response.getheaders()}, body


def test_an_overlong_path_is_414_not_an_empty_reply(www, capfd):
    with running(www) as address:
        for path in ("/" + "a" * 8000, "/" + "b" * 300 + ".tar", "/x/" + "c" * (MAX_TARGET_CHARS + 1)):
            status, _, body = get(address, path)  # one name of 300 > NAME_MAX, still under the 2048 limit
            assert status == 414 and body == b"414 Request-URI Too Long\n", path[:20]
        assert get(address, "/small.json")[0] == 200  # and the server still serves
    assert "Traceback" not in capfd.readouterr().err


def connection_threads() -> int:
    """Threads serving a connection (socketserver names them after process_request_thread)."""
    return sum(1 for t in threading.enumerate() if "process_request" in t.name)


def leave_early(address: tuple[str, int], reset: bool) -> None:
    """Ask for the big file, read a little of it, and go away (closing, or resetting the connection)."""
    with socket.create_connection(address, timeout=10) as sock:
        sock.sendall(b"GET /big.tar HTTP/1.1\r\nHost: x\r\n\r\n")
        sock.recv(4096)
        if reset:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))


@pytest.mark.parametrize("quiet", [True, False])
def test_clients_that_go_away_cost_one_quiet_line_at_most(www, capfd, quiet):
    clients = 8
    with running(www, quiet=quiet) as address:
        before = connection_threads()
        for n in range(clients):
            leave_early(address, reset=bool(n % 2))
        deadline = time.monotonic() + 15
        while connection_threads() > before and time.monotonic() < deadline:
            time.sleep(0.05)  # each thread notices when it writes next, then ends
        assert connection_threads() <= before
        assert get(address, "/small.json")[0] == 200
    err = capfd.readouterr().err
    assert "Traceback" not in err and "BrokenPipeError" not in err and "ConnectionResetError" not in err, err
    gone = [line for line in err.splitlines() if "client gone" in line]
    assert gone == [] if quiet else 1 <= len(gone) <= clients, err
    if not quiet:
        assert all("GET /big.tar" in line for line in gone), gone


def test_idle_and_half_open_connections_are_closed_after_the_idle_timeout(www, capfd):
    with running(www, idle_timeout=1.0) as address:
        before = connection_threads()
        sockets = [socket.create_connection(address, timeout=10) for _ in range(60)]
        for n, sock in enumerate(sockets):
            if n % 3 == 1:
                sock.sendall(b"GET /small.json HTTP/1.1\r\n")  # half a request, then silence
            elif n % 3 == 2:  # a whole request, then an idle keep-alive connection
                sock.sendall(b"GET /small.json HTTP/1.1\r\nHost: x\r\n\r\n")
        held, until = 0, time.monotonic() + 0.8
        while time.monotonic() < until:
            held = max(held, connection_threads() - before)
        assert held >= 10  # one thread per open connection
        deadline = time.monotonic() + 10
        for sock in sockets:  # the server closes each one: the client reads its answer (if any), then the end
            data = b""
            while chunk := sock.recv(65536):
                data += chunk
            assert time.monotonic() < deadline
            assert data == b"" or data.startswith(b"HTTP/1.1 200"), data[:40]
            sock.close()
        time.sleep(0.3)
        assert connection_threads() <= before  # no thread left holding a connection
        assert get(address, "/small.json")[0] == 200
    assert "Traceback" not in capfd.readouterr().err


def test_a_range_of_another_unit_is_ignored_and_bytes_ranges_still_work(www):
    data = (www / "small.json").read_bytes()
    with running(www) as address:
        status, headers, body = get(address, "/small.json", {"Range": "items=0-5"})
        assert status == 200 and body == data and "content-range" not in headers  # RFC 9110: unknown unit ignored
        status, headers, body = get(address, "/small.json", {"Range": "Bytes=0-5"})  # units are case-insensitive
        assert status == 206 and body == data[:6] and headers["content-range"] == f"bytes 0-5/{len(data)}"
        status, headers, _ = get(address, "/small.json", {"Range": f"bytes={len(data)}-"})
        assert status == 416 and headers["content-range"] == f"bytes */{len(data)}"


def test_the_idle_timeout_is_an_option_of_the_command(www):
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "smartpretrain.schema.cli", "serve", str(www), "--port",
                                str(port), "--idle-timeout", "0.5", "--quiet"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                sock = socket.create_connection(("127.0.0.1", port), timeout=10)
                break
            except OSError:
                assert process.poll() is None and time.monotonic() < deadline, process.stderr.read().decode()
                time.sleep(0.1)
        started = time.monotonic()
        assert sock.recv(10) == b""  # closed by the server, not by the client's 10 s timeout
        assert time.monotonic() - started < 5
        sock.close()
    finally:
        process.terminate()
        process.wait(timeout=10)
    assert b"Traceback" not in process.stderr.read()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
