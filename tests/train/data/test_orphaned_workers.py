"""sp-train's DataLoader workers die with the trainer: after `kill -9` or SIGTERM of a real `sp-train pretrain`
with 2 workers, both are gone within seconds (they were alive 28 minutes later, issue 28 point 6). Linux /proc only
(psutil is not a dependency)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan's exit may wait for a reaper that a container's PID 1 never is)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_dataloader_workers_die_with_the_trainer(run_shards: Path, tmp_path: Path, how: signal.Signals) -> None:
    command = [str(Path(sys.executable).with_name("sp-train")), "pretrain", "--shards", str(run_shards),
               "--out", str(tmp_path / "run"), "--model", "hivt64", "--model-option", "embed_dim=16",
               "--model-option", "num_heads=2", "--epochs", "1000", "--batch-size", "2", "--workers", "2",
               "--device", "cpu", "--checkpoint-every", "100000", "--no-progress"]
    workers: list[int] = []
    trainer = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and len(workers) < 2:
            assert trainer.poll() is None, trainer.stderr.read().decode()[-2000:]
            workers = [pid for pid in _children(trainer.pid) if _running(pid)]
            time.sleep(0.5)
        assert len(workers) == 2, "the trainer did not start its 2 DataLoader workers"
        time.sleep(3)  # let them fill their prefetch queues (a worker blocked on a full queue is the hard case)
        os.kill(trainer.pid, how)
        trainer.wait(30)
        gone_by = time.monotonic() + 10
        while time.monotonic() < gone_by and any(_running(pid) for pid in workers):
            time.sleep(0.2)
        alive = [pid for pid in workers if _running(pid)]
        assert not alive, f"DataLoader workers {alive} outlived the trainer ({how.name})"
    finally:
        if trainer.poll() is None:
            trainer.kill()
        for pid in workers:  # the test's own leftovers, if the check failed
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
