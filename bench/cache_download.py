"""What a cold epoch over HTTP with a local cache spends on downloads, and the two choices made for it.

1. One shard downloaded into the cache (hashed and written as it arrives, schema/storage/cache.py) through
   http.client's reader in 1 MB pieces (the earlier way) and straight from the socket in 8 MB pieces
   (schema/storage/http_body.py): alone, beside a pure-Python thread, and beside a ShardStream decoding a local
   copy of the set in the same process (what a read-ahead thread sees). Each return from a call that released the
   GIL waits for the other thread to let go of it: the fewer pieces, the fewer waits.
2. ShardStream's cold epoch (a fresh cache each run, 0 workers) without and with fetching ahead into the cache
   (train/data/cache_fill.py, `SP_CACHE_FILL_AHEAD=0` vs the default), interleaved.

Usage: .venv/bin/python bench/cache_download.py [--work /tmp/i29] [--repeats 5]
Data: the scenarios bench/stream_peers.py writes (`--work` reuses them; generated when missing).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from _common import REPO, bench_parser, loadavg, machine
from smartpretrain.schema.storage.cache import _CheckedFile
from smartpretrain.schema.storage.http import HttpStorage
from smartpretrain.schema.storage.http_body import stream_body
from smartpretrain.train.data.stream import ShardStream
from stream_peers import make_data, start_server

METHODS = {"http.client reader, 1 MB pieces": (False, 1 << 20), "socket, 8 MB pieces": (True, 8 << 20)}
COLD_EPOCH = """
import json, sys, time
from smartpretrain.train.data.stream import ShardStream
stream = ShardStream([sys.argv[1]], batch_size=32, shuffle_buffer=64, cache_dir=sys.argv[2])
start = time.perf_counter()
count = sum(1 for _ in stream)
print(json.dumps(count / (time.perf_counter() - start)))
"""


def download_seconds(url: str, plain: bool, piece: int, target: Path) -> float:
    storage = HttpStorage()
    start = time.perf_counter()
    with open(target, "wb") as f:
        sink = _CheckedFile(f)
        storage._request(url, None, None,
                         lambda response, status, _: stream_body(response, sink, piece, storage.timeout, plain=plain),
                         sink.restart)
    return time.perf_counter() - start


class Beside:
    """A thread that keeps the GIL busy while downloads run: a pure-Python loop, or a ShardStream decoding."""

    def __init__(self, kind: str, local_set: Path) -> None:
        self.kind, self.local_set, self.stop = kind, local_set, threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        if self.kind == "python loop":
            x = 0
            while not self.stop.is_set():
                for i in range(1000):
                    x += i
            return
        stream = ShardStream([str(self.local_set)], batch_size=32, shuffle_buffer=64)
        while not self.stop.is_set():
            for _ in stream:
                if self.stop.is_set():
                    return

    def __enter__(self) -> Beside:
        if self.kind != "alone":
            self.thread.start()
            time.sleep(0.5)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join()


def main() -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--work", type=Path, default=None, help="the stream_peers data folder (reused)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="cache-download-"))
    info = machine()
    ours, _ = make_data(work, 200, 2000, 256)
    shard = sorted(ours.glob("shard-*.tar"))[0]
    server, base = start_server(ours.parent, work / "cache-download-requests.log")
    results: dict = {"machine": info, "shard_bytes": shard.stat().st_size, "downloads": {}, "cold_epoch": {}}
    try:
        url = f"{base}{ours.name}/{shard.name}"
        target = work / "download.tmp"
        for beside in ("alone", "python loop", "ShardStream decoding"):
            times: dict[str, list[float]] = {name: [] for name in METHODS}
            with Beside(beside, ours):
                for _ in range(args.repeats):
                    for name, (plain, piece) in METHODS.items():
                        times[name].append(download_seconds(url, plain, piece, target))
            results["downloads"][beside] = {name: statistics.median(t) for name, t in times.items()}
            old, new = (results["downloads"][beside][name] for name in METHODS)
            print(f"one {shard.stat().st_size / 1e6:.0f} MB shard, {beside}: " + ", ".join(
                f"{name} {t * 1000:.0f} ms" for name, t in results["downloads"][beside].items())
                + f"; the socket's speed {old / new:.2f}x the reader's", flush=True)
        target.unlink(missing_ok=True)
        rates: dict[str, list[float]] = {"no fill (SP_CACHE_FILL_AHEAD=0)": [], "fill ahead (default)": []}
        for _ in range(args.repeats):
            for name in rates:
                env = {**os.environ, "SP_CACHE_FILL_AHEAD": "0"} if name.startswith("no fill") else \
                    {k: v for k, v in os.environ.items() if k != "SP_CACHE_FILL_AHEAD"}
                with tempfile.TemporaryDirectory(dir=work) as cache:
                    out = subprocess.run([sys.executable, "-c", COLD_EPOCH, f"{base}{ours.name}/", cache], env=env,
                                         capture_output=True, text=True, check=True, cwd=REPO)
                rates[name].append(json.loads(out.stdout))
        results["cold_epoch"] = {name: statistics.median(r) for name, r in rates.items()}
        without, with_fill = results["cold_epoch"].values()
        print(f"ShardStream cold epoch over HTTP, 0 workers: {without:.0f} scenarios/s without the fill, "
              f"{with_fill:.0f} with it ({with_fill / without:.2f}x); medians of {args.repeats}", flush=True)
    finally:
        server.terminate()
    results["loadavg_at_end"] = loadavg()
    print(f"load average at start {info['loadavg_at_start']}, at end {results['loadavg_at_end']}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
