"""A full disk while `sp-shards mirror` or `sp-convert` writes: one `error:` line naming the file being written and
the filesystem it is on (mount point, type, what is left), not `?` and the device of the current folder; exit 1,
no traceback, nothing left that looks complete.

On a real small filesystem (a tmpfs mounted in a private mount namespace: `unshare`, as root or in a user
namespace) where the machine allows one, and always with ENOSPC injected at the write call."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from full_disk import FullDisk
from smartpretrain.schema import setio
from smartpretrain.schema.serve import make_server
from synthetic_shards import write_synthetic_set


@contextlib.contextmanager
def serving(root: Path) -> Iterator[str]:
    server = make_server(root)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("disk-full-src")
    write_synthetic_set(root / "a", 12, 2)
    return root


@pytest.fixture
def full_disk(tmp_path, monkeypatch) -> Path:
    """A folder that /proc/self/mounts (a stand-in) says is a tmpfs of its own, where every file write fails with
    ENOSPC; the current folder is elsewhere, on another filesystem."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounts = tmp_path / "mounts"
    mounts.write_text(f"overlay / overlay rw 0 0\ntmpfs {disk} tmpfs rw,size=64k 0 0\n")
    monkeypatch.setattr(setio, "MOUNTS_FILE", mounts)
    real_open = open

    def opening(path, mode="r", *args, **kwargs):
        handle = real_open(path, mode, *args, **kwargs)
        return FullDisk(handle) if "w" in mode and str(path).startswith(str(disk)) else handle

    monkeypatch.setattr(setio, "open", opening, raising=False)
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return disk


def no_temp_files(folder: Path) -> bool:
    return not any(p.name.startswith(".") for p in folder.rglob("*"))


def test_mirror_on_a_full_disk_names_the_file_and_its_filesystem(served, full_disk, sp_shards):
    dest = full_disk / "copy"
    with serving(served) as url:
        result = sp_shards("mirror", url + "a/", dest, "-q", "--jobs", "1")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    set_folder = dest / "synthetic" / "train"
    assert re.fullmatch(rf"error: {re.escape(str(set_folder))}/shard-000000\.json: no space left on the tmpfs "
                        rf"filesystem mounted at {re.escape(str(full_disk))} \(.+ free with the partial file "
                        r"removed\)\n", result.stderr), result.stderr
    assert not (set_folder / "manifest.json").exists() and no_temp_files(dest)


def test_convert_on_a_full_disk_names_the_file_and_its_filesystem(full_disk, sp_convert, tmp_path):
    native = tmp_path / "native"
    made = sp_convert("sample", "argoverse2", "--out", native, "--scenarios", 2, "--seed", 3, "--quiet")
    assert made.exit_code == 0, made.output
    out = full_disk / "shards"
    result = sp_convert("argoverse2", native / "train", "--out", out, "--quiet")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = result.stderr.strip().splitlines()
    assert f"{out}/argoverse2/train/shard-000000.tar: no space left on the tmpfs filesystem mounted at " \
           f"{full_disk} (" in line, line
    assert "?" not in line and str(tmp_path / "cwd") not in line
    assert not (out / "argoverse2" / "train" / "manifest.json").exists() and no_temp_files(out)


def private_tmpfs_prefix() -> list[str] | None:
    """The command prefix that runs a command in a private mount namespace (root: `unshare -m`; others: with a
    user namespace, `unshare -rm`), or None where this machine allows neither."""
    unshare = shutil.which("unshare")
    if unshare is None:
        return None
    prefix = [unshare, "-m"] if os.geteuid() == 0 else [unshare, "-rm"]
    probe = subprocess.run([*prefix, "sh", "-c", "mount -t tmpfs -o size=16k tmpfs /mnt && umount /mnt"],
                           capture_output=True, timeout=30)
    return prefix if probe.returncode == 0 else None


def on_small_tmpfs(mount: Path, size_kib: int, command: list[str]) -> subprocess.CompletedProcess:
    """`command` with a `size_kib` KiB tmpfs mounted at `mount`, in a private mount namespace (gone afterwards)."""
    prefix = private_tmpfs_prefix()
    if prefix is None:
        pytest.skip("cannot mount a tmpfs here (needs root, or unshare with user namespaces); the injected-ENOSPC "
                    "tests cover the message")
    mount.mkdir(parents=True, exist_ok=True)
    script = f'mount -t tmpfs -o size={size_kib}k tmpfs "$0" && exec "$@"'
    return subprocess.run([*prefix, "sh", "-c", script, str(mount), *command], capture_output=True, text=True,
                          timeout=300)


def test_mirror_onto_a_real_small_tmpfs(served, tmp_path):
    mount = tmp_path / "small"
    with serving(served) as url:
        result = on_small_tmpfs(mount, 24, [sys.executable, "-m", "smartpretrain.schema.cli", "mirror", url + "a/",
                                            str(mount / "copy"), "-q", "--jobs", "1"])
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert re.fullmatch(rf"error: {re.escape(str(mount))}/copy/synthetic/train/shard-\d{{6}}\.(tar|json): no space "
                        rf"left on the tmpfs filesystem mounted at {re.escape(str(mount))} \(.+ of 24\.0 KiB free "
                        r"with the partial file removed\)\n", result.stderr), result.stderr
