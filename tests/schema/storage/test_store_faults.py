"""`s3://` reads through a proxy that cuts bodies on purpose, in front of a local S3 (moto's server, no network).

s3fs retries a cut body itself, five times in about two seconds, then raises aiohttp's ClientPayloadError, which is
no OSError; the reader must retry that too, inside its own budget, and report what stays cut as one ShardError."""

from __future__ import annotations

import contextlib
import http.client
import http.server
import re
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.schema.storage.retry import RETRY_BUDGET_ENV
from synthetic_shards import write_synthetic_set

for _module in ("boto3", "moto.server", "s3fs"):
    pytest.importorskip(_module, reason=f"the object-store fault test needs moto[server] and s3fs ({_module} "
                                        "missing: pip install -e '.[test]')")

import boto3  # noqa: E402 - only after the skip above
import s3fs  # noqa: E402
from moto.server import ThreadedMotoServer  # noqa: E402

BUCKET = "sp-faults"
HOP_BY_HOP = {"connection", "keep-alive", "transfer-encoding", "content-length", "proxy-connection"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Cuts:
    """How many GETs of each key (by the end of its path) are cut, and which were."""

    left: dict[str, int]
    done: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def take(self, path: str) -> bool:
        with self.lock:
            for suffix, count in self.left.items():
                if path.split("?")[0].endswith(suffix) and count != 0:
                    self.left[suffix] = count - 1  # a negative count: always
                    self.done.append(suffix)
                    return True
        return False


def proxy_handler(upstream: int, cuts: Cuts) -> type:
    class CuttingProxy(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: object) -> None:
            pass

        def _forward(self) -> None:
            body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
            connection = http.client.HTTPConnection("127.0.0.1", upstream, timeout=30)
            headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP_BY_HOP}
            connection.request(self.command, self.path, body=body or None, headers=headers)
            response = connection.getresponse()
            data = response.read()
            connection.close()
            self.send_response(response.status)
            for key, value in response.getheaders():
                if key.lower() not in HOP_BY_HOP:
                    self.send_header(key, value)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            if self.command == "GET" and len(data) > 1 and cuts.take(self.path):
                self.wfile.write(data[: len(data) // 2])
                self.wfile.flush()
                self.close_connection = True
                return
            if self.command != "HEAD":
                self.wfile.write(data)

        do_GET = do_HEAD = do_PUT = do_POST = do_DELETE = _forward

    return CuttingProxy


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Iterator[tuple[str, Path, Cuts]]:
    """(s3:// URL of a synthetic set, its local folder, the proxy's cuts) with AWS_ENDPOINT_URL on the proxy."""
    folder = tmp_path_factory.mktemp("store-faults") / "set"
    write_synthetic_set(folder, 6, 2)
    moto_port = free_port()
    moto = ThreadedMotoServer(ip_address="127.0.0.1", port=moto_port, verbose=False)
    moto.start()
    cuts = Cuts({})
    proxy = http.server.ThreadingHTTPServer(("127.0.0.1", 0), proxy_handler(moto_port, cuts))
    proxy.daemon_threads = True
    threading.Thread(target=proxy.serve_forever, daemon=True).start()
    work = folder.parent
    with pytest.MonkeyPatch.context() as mp:
        for name, value in {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{proxy.server_address[1]}",
                            "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                            "AWS_DEFAULT_REGION": "us-east-1", "AWS_CONFIG_FILE": str(work / "no-config"),
                            "AWS_SHARED_CREDENTIALS_FILE": str(work / "no-credentials"),
                            "AWS_EC2_METADATA_DISABLED": "true"}.items():
            mp.setenv(name, value)
        for name in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL_S3", "AWS_IGNORE_CONFIGURED_ENDPOINT_URLS"):
            mp.delenv(name, raising=False)
        s3fs.S3FileSystem.clear_instance_cache()
        try:
            client = boto3.client("s3", endpoint_url=f"http://127.0.0.1:{moto_port}")
            client.create_bucket(Bucket=BUCKET)
            for path in sorted(folder.iterdir()):
                client.put_object(Bucket=BUCKET, Key=f"set/{path.name}", Body=path.read_bytes())
            yield f"s3://{BUCKET}/set/", folder, cuts
        finally:
            s3fs.S3FileSystem.clear_instance_cache()
            with contextlib.suppress(Exception):
                proxy.shutdown()
                proxy.server_close()
            moto.stop()


def test_a_body_cut_more_often_than_s3fs_retries_is_read_in_the_end(store, monkeypatch, capfd):
    url, folder, cuts = store
    monkeypatch.setenv(RETRY_BUDGET_ENV, "30")
    cuts.left, cuts.done[:] = {"set/shard-000001.tar": 8}, []
    (shard_set,) = ShardSet.resolve(url + "manifest.json")
    assert bytes(shard_set.read_shard(1)) == (folder / "shard-000001.tar").read_bytes()
    assert len(cuts.done) == 8  # more cuts than s3fs's own five tries: the reader's retries did the rest
    assert re.search(rf"warning: {re.escape(url)}shard-000001\.tar: \w*Error: .+; try 2 in 0\.5 s",
                     capfd.readouterr().err)


def test_a_body_that_stays_cut_is_one_shard_error(store, monkeypatch):
    url, _, cuts = store
    monkeypatch.setenv(RETRY_BUDGET_ENV, "1")
    cuts.left, cuts.done[:] = {"set/shard-000002.tar": -1}, []
    (shard_set,) = ShardSet.resolve(url + "manifest.json")
    with pytest.raises(ShardError, match=rf"^{re.escape(url)}shard-000002\.tar: .+; gave up after \d+ tr(y|ies) in "
                                         r"[\d.]+ s \(retry budget 1 s, SP_RETRY_BUDGET_S\)$"):
        shard_set.read_shard(2)
    cuts.left = {}
