"""An HTTP body streamed into a Sink in few, large pieces, for the shard downloads of the local cache.

A download runs in a read-ahead thread while the decoding thread holds the GIL most of the time. Each time the
download comes back from a call that released the GIL (a socket read, a hash, a file write) it waits for the
decoder to let go, up to the switch interval. http.client's reader returns one socket read's worth at a time, so
a shard took a wait per megabyte and downloaded several times slower beside the decoder than alone
(`bench/cache_download.py`; figures in bench/README.md, "Figures behind the code"). On plain http over Linux the
body is instead read from the socket with MSG_WAITALL, one read per `piece`, the socket briefly blocking with
SO_RCVTIMEO as its read timeout: a handful of waits per shard. Elsewhere (https, chunked bodies, other systems)
http.client's reader is used, `piece` at a time.
"""

from __future__ import annotations

import contextlib
import http.client
import os
import socket
import struct
import sys
from collections.abc import Iterator

from smartpretrain.schema.storage.base import Sink


class _Received:
    """The length of a body received so far, where http.client.IncompleteRead wants the partial body itself."""

    def __init__(self, count: int) -> None:
        self.count = count

    def __len__(self) -> int:
        return self.count


def stream_body(response: http.client.HTTPResponse, sink: Sink, piece: int, timeout: float, *, plain: bool) -> None:
    """The rest of `response`'s body written into `sink` (`piece` bytes a buffer, reused); IncompleteRead when the
    body ends before its Content-Length, TimeoutError when the server is silent for `timeout` s. `plain`: the
    connection is unencrypted TCP (http://), whose socket may be read directly."""
    buffer = memoryview(bytearray(piece))
    remaining = response.length
    direct = plain and remaining is not None and not response.chunked and sys.platform.startswith("linux")
    if not direct:
        received = 0
        while n := response.readinto(buffer):
            sink.write(buffer[:n])
            received += n
        if response.length:  # bytes of the Content-Length still missing: http.client's readinto does not raise
            raise http.client.IncompleteRead(_Received(received), response.length)
        return
    expected = remaining
    first = response.fp.read1(min(piece, remaining)) if remaining else b""  # what the header read buffered
    if first:
        sink.write(first)
        remaining -= len(first)
    with _blocking_socket(response.fileno(), timeout) as sock:
        while remaining > 0:
            want = min(piece, remaining)
            filled = _receive(sock, buffer[:want])
            if filled:
                sink.write(buffer[:filled])
                remaining -= filled
            if filled < want:  # the server closed the connection early
                break
    response.length = 0
    if remaining:
        raise http.client.IncompleteRead(_Received(expected - remaining), remaining)


def _receive(sock: socket.socket, view: memoryview) -> int:
    """Fill `view` from `sock`: one read that returns when it is full (MSG_WAITALL), again after a signal; fewer
    bytes only at the end of the stream."""
    filled = 0
    while filled < len(view):
        try:
            n = sock.recv_into(view[filled:], len(view) - filled, socket.MSG_WAITALL)
        except BlockingIOError as exc:  # SO_RCVTIMEO ran out with nothing received
            raise TimeoutError("timed out") from exc
        if n == 0:
            break
        filled += n
    return filled


@contextlib.contextmanager
def _blocking_socket(fd: int, timeout: float) -> Iterator[socket.socket]:
    """A second handle on the connection's socket, blocking, with `timeout` as the kernel's receive timeout; the
    socket is put back as http.client left it (non-blocking: its own timeout) afterwards."""
    sock = socket.socket(fileno=os.dup(fd))
    seconds = int(timeout)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                        struct.pack("ll", seconds, int((timeout - seconds) * 1e6)))
        sock.setblocking(True)
        yield sock
    finally:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", 0, 0))
            sock.setblocking(False)
        sock.close()
