"""Serving for real: nginx with SERVING.md's own server block (where nginx is installed) and `sp-shards serve`;
every shard streamed through the project's reader with sha256 checks, one scenario by Range, bad input refused."""

from __future__ import annotations

import contextlib
import http.client
import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from smartpretrain.schema import ARRAY_FIELDS, SCHEMA_VERSION, SchemaVersionError
from smartpretrain.schema.codec import decode
from smartpretrain.schema.serve import make_server
from smartpretrain.schema.shards import ShardError
from smartpretrain.train.remote import RemoteError, fetch_member
from smartpretrain.train.source import ShardSource
from tooling_tree import build_tree

tree = pytest.fixture(scope="session", name="tree")(build_tree)

DOCS = Path(__file__).resolve().parents[2] / "schema"
NGINX = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(port: int, process: subprocess.Popen | None = None, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"server exited with {process.returncode}: {process.stderr.read().decode()}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listening on 127.0.0.1:{port}")


def nginx_config(root: Path, port: int, tmp: Path) -> str:
    """SERVING.md's server block, with this test's port and root, inside a main config that keeps every file
    nginx writes under tmp."""
    block = re.search(r"```nginx\n(.*?)```", (DOCS / "SERVING.md").read_text(), re.S).group(1)
    assert "listen 127.0.0.1:8080;" in block and "root /srv/shards;" in block
    block = block.replace("listen 127.0.0.1:8080;", f"listen 127.0.0.1:{port};").replace(
        "root /srv/shards;", f"root {root};")
    temps = "\n".join(f"    {name}_temp_path {tmp / name};" for name in ("client_body", "proxy", "fastcgi", "uwsgi",
                                                                       "scgi"))
    user = "user root root;\n" if os.geteuid() == 0 else ""  # tmp folders are 0700: workers must read them
    return (f"{user}daemon off;\nworker_processes 1;\npid {tmp / 'nginx.pid'};\nerror_log {tmp / 'error.log'};\n"
            f"events {{ worker_connections 64; }}\nhttp {{\n    access_log {tmp / 'access.log'};\n{temps}\n"
            f"{block}}}\n")


@contextlib.contextmanager
def nginx(root: Path, tmp: Path) -> Iterator[str]:
    tmp.mkdir(parents=True, exist_ok=True)
    port = free_port()
    (tmp / "nginx.conf").write_text(nginx_config(root, port, tmp))
    process = subprocess.Popen([NGINX, "-p", str(tmp), "-e", str(tmp / "error.log"), "-c",
                                str(tmp / "nginx.conf")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(port, process)
        yield f"http://127.0.0.1:{port}/"
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


@contextlib.contextmanager
def builtin(root: Path) -> Iterator[str]:
    server = make_server(root)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


SERVERS = ["nginx", "builtin"]


@pytest.fixture(scope="module")
def published(tree, tmp_path_factory) -> tuple[Path, str]:
    """The AV2 set under SERVING.md's versioned layout, plus damaged copies next to it."""
    www = tmp_path_factory.mktemp("www")
    manifest = json.loads((tree.av2 / "manifest.json").read_text())
    rel = f"v{SCHEMA_VERSION.split('.')[0]}/argoverse2/train/{manifest['converter']['config_hash']}"
    shutil.copytree(tree.av2, www / rel)
    truncated = Path(shutil.copytree(tree.av2, www / "bad" / "truncated"))
    shard = truncated / "shard-000002.tar"
    shard.write_bytes(shard.read_bytes()[:-1500])
    major = Path(shutil.copytree(tree.av2, www / "bad" / "major"))
    m = json.loads((major / "manifest.json").read_text())
    (major / "manifest.json").write_text(json.dumps({**m, "schema_version": "2.0.0"}))
    mismatch = Path(shutil.copytree(tree.av2, www / "bad" / "mismatch"))
    m = json.loads((mismatch / "manifest.json").read_text())
    m["shards"][0]["count"] += 1
    (mismatch / "manifest.json").write_text(json.dumps(m))
    (www / rel / ".shard-000009.tar.tmp-1").write_bytes(b"half a shard")
    return www, rel


@pytest.fixture(scope="module", params=SERVERS)
def server(request, published, tmp_path_factory) -> Iterator[str]:
    www, _ = published
    if request.param == "nginx":
        if NGINX is None:
            pytest.skip("nginx is not installed (.ci/run installs it from Debian); sp-shards serve is tested")
        with nginx(www, tmp_path_factory.mktemp("nginx")) as url:
            yield url
    else:
        with builtin(www) as url:
            yield url


def assert_equal(a, b) -> None:  # noqa: ANN001 - two Scenarios
    assert a.meta() == b.meta() and a.track_id == b.track_id
    for name in ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_every_shard_over_http_equals_the_local_set(tree, published, server):
    local = {sc.scenario_id: sc for sc in tree.scenarios(tree.av2)}
    (remote,) = ShardSource.resolve(server + published[1] + "/manifest.json")
    assert remote.manifest == json.loads((tree.av2 / "manifest.json").read_text())
    seen = []
    for shard in range(len(remote.manifest["shards"])):
        data = remote.read_shard(shard, verify=True)  # size and sha256 against the manifest
        for key, offset, size in remote.members(shard, data):
            sc = decode(data[offset:offset + size])
            assert key.endswith(sc.scenario_id)
            assert_equal(sc, local[sc.scenario_id])
            seen.append(sc.scenario_id)
    assert seen == sorted(local) and len(seen) == 6


def test_one_scenario_by_range_through_the_member_index(tree, published, server):
    base = server + published[1] + "/"
    entry = json.loads((tree.av2 / "manifest.json").read_text())["shards"][2]
    record = json.loads(urllib.request.urlopen(base + entry["index"]).read())
    name, offset, size = record["members"][-1]
    request = urllib.request.Request(base + entry["path"], headers={"Range": f"bytes={offset}-{offset + size - 1}"})
    with urllib.request.urlopen(request) as response:
        assert response.status == 206
        assert response.headers["Content-Range"] == f"bytes {offset}-{offset + size - 1}/{entry['bytes']}"
        assert int(response.headers["Content-Length"]) == size
        assert "immutable" in response.headers["Cache-Control"]
        body = response.read()
    sc = decode(fetch_member(base + entry["path"], offset, size))
    assert decode(body).scenario_id == sc.scenario_id and name.endswith(f"/{sc.scenario_id}.scenario.msgpack")
    assert_equal(sc, next(s for s in tree.scenarios(tree.av2) if s.scenario_id == sc.scenario_id))
    with urllib.request.urlopen(base + "manifest.json") as response:
        assert response.headers["Cache-Control"] == "no-cache"


def test_bad_input_over_http_is_a_clear_error(published, server):
    with pytest.raises(ShardError, match=r"bad/truncated/shard-000002\.tar: \d+ bytes, manifest says \d+ "
                                         r"\(truncated or replaced\?\)"):
        (bad,) = ShardSource.resolve(server + "bad/truncated/manifest.json")
        bad.read_shard(2)
    (bad,) = ShardSource.resolve(server + "bad/truncated/manifest.json")
    record = json.loads(urllib.request.urlopen(server + "bad/truncated/shard-000002.json").read())
    _, offset, size = record["members"][-1]
    with pytest.raises(RemoteError, match="HTTP 416"):
        fetch_member(bad.location(2), bad.manifest["shards"][2]["bytes"] + 10, size)
    with pytest.raises(SchemaVersionError, match=f"data has schema version 2.0.0, this reader speaks {SCHEMA_VERSION}"):
        ShardSource.resolve(server + "bad/major/manifest.json")
    (bad,) = ShardSource.resolve(server + "bad/mismatch/")
    with pytest.raises(ShardError, match="shard-000000.tar: 2 samples, manifest says 3"):
        bad.members(0, bad.read_shard(0, verify=True))
    with pytest.raises(RemoteError, match="HTTP 404"):
        urllib_get(server + published[1] + "/.shard-000009.tar.tmp-1")


def urllib_get(url: str) -> bytes:
    from smartpretrain.train.remote import fetch

    return fetch(url, retries=0)


def test_schema_doc_http_and_webdataset_snippet(tree, published, server, monkeypatch):
    """SCHEMA.md §7's second snippet (webdataset locally, sha256 and one Range read over HTTP) runs as written."""
    section = (DOCS / "SCHEMA.md").read_text().split("## 7. Reading our shards without smartpretrain")[1]
    first, second = re.findall(r"```python\n(.*?)```", section.split("\n## 8.")[0], re.S)
    second = second.replace('BASE = "http://127.0.0.1:8000/argoverse2/train/"',
                            f'BASE = "{server}{published[1]}/"')
    monkeypatch.chdir(tree.root)
    namespace: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(first, "SCHEMA.md §7 (1)", "exec"), namespace)  # noqa: S102 - our own documentation
        exec(compile(second, "SCHEMA.md §7 (2)", "exec"), namespace)  # noqa: S102
    name, scenario_id = out.getvalue().splitlines()[-1].split()
    assert name.endswith(f"/{scenario_id}.scenario.msgpack")
    local = next(s for s in tree.scenarios(tree.av2) if s.scenario_id == scenario_id)
    np.testing.assert_array_equal(namespace["one"]["position"], local.position)
    assert namespace["sample"]["scenario_id"] == tree.scenarios(tree.av2)[-1].scenario_id  # webdataset saw all


def raw_request(url: str, path: str, method: str = "GET", headers: dict | None = None
                ) -> tuple[int, dict, bytes]:
    host, port = url.removeprefix("http://").rstrip("/").split(":")
    connection = http.client.HTTPConnection(host, int(port), timeout=10)
    connection.putrequest(method, path, skip_accept_encoding=True)
    for key, value in (headers or {}).items():
        connection.putheader(key, value)
    connection.endheaders()
    response = connection.getresponse()
    body = response.read()
    connection.close()
    return response.status, {k.lower(): v for k, v in response.getheaders()}, body


def test_builtin_server_ranges_and_traversal(published, tmp_path):
    www, rel = published
    (www.parent / "secret.txt").write_text("outside the root")
    os.symlink(www.parent / "secret.txt", www / "link.txt")
    shard = www / rel / "shard-000000.tar"
    data, path = shard.read_bytes(), f"/{rel}/shard-000000.tar"
    with builtin(www) as url:
        assert raw_request(url, path, headers={"Range": "bytes=-100"})[2] == data[-100:]
        status, headers, body = raw_request(url, path, headers={"Range": "bytes=1000-"})
        assert status == 206 and body == data[1000:] and headers["content-range"] == f"bytes 1000-{len(data) - 1}/" \
                                                                                    f"{len(data)}"
        status, headers, body = raw_request(url, path, headers={"Range": f"bytes={len(data)}-"})
        assert status == 416 and headers["content-range"] == f"bytes */{len(data)}"
        status, headers, body = raw_request(url, path, "HEAD")
        assert status == 200 and body == b"" and int(headers["content-length"]) == len(data)
        assert headers["accept-ranges"] == "bytes"
        status, _, body = raw_request(url, path, headers={"Range": "bytes=0-9,20-29"})
        assert status == 200 and body == data  # several ranges: the whole file, as RFC 9110 allows
        for evil in ("/../secret.txt", "/%2e%2e/secret.txt", f"/{rel}/../../../../../secret.txt", "/link.txt",
                     "/..%2fsecret.txt", f"/{rel}/", "/", f"/{rel}/.shard-000009.tar.tmp-1", "/x%00.tar"):
            status, _, body = raw_request(url, evil)
            assert status == 404 and b"outside" not in body, evil


def test_sp_shards_serve_command(published, tree):
    www, rel = published
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "smartpretrain.schema.cli", "serve", str(www), "--port",
                                str(port), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(port, process, timeout=30)
        (remote,) = ShardSource.resolve(f"http://127.0.0.1:{port}/{rel}/")
        assert sum(remote.counts) == 6
        data = remote.read_shard(0)
        assert data == (tree.av2 / "shard-000000.tar").read_bytes()
    finally:
        process.terminate()
        process.wait(timeout=10)
