"""A full disk while `sp-train` writes a checkpoint: one `error:` line naming the checkpoint and the filesystem
(mount point, type, what is left), exit 1, no traceback (torch's writer used to raise a RuntimeError naming no
file) and no temporary file left; temporary files a killed writer left are removed, and said, when the run is
resumed. With ENOSPC injected at the write, and on a real small tmpfs where the machine allows one."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from full_disk import FullDisk
from smartpretrain.schema import setio
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.runtime import run_folder
from smartpretrain.train.runtime.run_folder import read_checkpoint
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner, Result

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})


def sp_train(*args: str | Path) -> Result:
    return CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])


def tiny_args(shards: Path, out: Path, *more: str) -> list[str | Path]:
    return ["pretrain", "--shards", shards, "--out", out, "--model", "tiny10", "--batch-size", "2", "--max-steps",
            "4", "--workers", "0", "--device", "cpu", "--seed", "5", "--checkpoint-every", "2", "--no-progress",
            "--no-tensorboard", *more]


def test_a_full_disk_at_a_checkpoint_is_one_line_and_leaves_no_temporary_file(run_shards: Path, tmp_path: Path,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    mounts = tmp_path / "mounts"
    mounts.write_text(f"overlay / overlay rw 0 0\ntmpfs {disk} tmpfs rw,size=64k 0 0\n")
    monkeypatch.setattr(setio, "MOUNTS_FILE", mounts)
    real_open = open

    def opening(path, mode="r", *args, **kwargs):
        handle = real_open(path, mode, *args, **kwargs)
        return FullDisk(handle) if "w" in mode and "checkpoints" in str(path) else handle

    monkeypatch.setattr(run_folder, "open", opening, raising=False)
    run = disk / "run"
    result = sp_train(*tiny_args(run_shards, run))
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = result.stderr.strip().splitlines()
    assert re.fullmatch(rf"error: {re.escape(str(run))}/checkpoints/step-000002\.pt: no space left on the tmpfs "
                        rf"filesystem mounted at {re.escape(str(disk))} \(.+ free with the partial file removed\)",
                        line), line
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == []  # nothing that looks like a checkpoint


def test_temporary_files_left_by_a_killed_writer_are_removed_on_resume(run_shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert sp_train(*tiny_args(run_shards, run, "--stop-after-steps", "2")).exit_code == 0
    stale = [run / "checkpoints" / ".step-000003.pt.tmp-4242", run / "checkpoints" / ".last.pt.tmp-4242",
             run / ".metrics.csv.tmp"]
    for path in stale:
        path.write_bytes(b"partial")
    resumed = sp_train("pretrain", "--resume", run, "--no-progress", "--no-tensorboard")
    assert resumed.exit_code == 0, resumed.output
    assert f"removed 3 temporary file(s) an interrupted write left in {run}: " in resumed.stderr
    assert not any(p.exists() for p in stale) and read_checkpoint(run / "checkpoints" / "last.pt")["step"] == 4


def private_tmpfs(size_kib: int, mount: Path, command: list[str]) -> subprocess.CompletedProcess | None:
    """`command` with a `size_kib` KiB tmpfs at `mount`, in a private mount namespace; None where not allowed."""
    prefix = ["unshare", "-m"] if os.geteuid() == 0 else ["unshare", "-rm"]
    try:
        probe = subprocess.run([*prefix, "sh", "-c", "mount -t tmpfs -o size=16k tmpfs /mnt && umount /mnt"],
                               capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    if probe.returncode != 0:
        return None
    mount.mkdir(parents=True, exist_ok=True)
    script = f'mount -t tmpfs -o size={size_kib}k tmpfs "$0" && exec "$@"'
    tests = str(Path(__file__).resolve().parents[1])  # tiny_backbone.py
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (tests, os.environ.get("PYTHONPATH")) if p)}
    return subprocess.run([*prefix, "sh", "-c", script, str(mount), *command], capture_output=True, text=True,
                          timeout=600, env=env)


def test_a_real_small_tmpfs_fills_at_the_checkpoint(run_shards: Path, tmp_path: Path) -> None:
    """24 KiB: config.json, environment.json and metrics.csv fit, the first checkpoint does not."""
    mount = tmp_path / "small"
    run = mount / "run"
    code = ("import sys; from tiny_backbone import TinyBackbone; from smartpretrain.train.backbones import register; "
            "register('tiny', TinyBackbone, {'tiny10': {'history_steps': 10, 'embed_dim': 16}}); "
            "from smartpretrain.train.cli import app; app(sys.argv[1:])")
    args = [str(a) for a in tiny_args(run_shards, run, "--log-every", "1")]
    done = private_tmpfs(24, mount, [sys.executable, "-c", code, *args])
    if done is None:
        pytest.skip("cannot mount a tmpfs here (needs root, or unshare with user namespaces); the injected-ENOSPC "
                    "test covers the message")
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith(f"error: {run}/checkpoints/") and f"no space left on the tmpfs filesystem mounted at " \
           f"{mount} (" in line, line
