"""Worker processes leave when the process that started them dies, instead of working (and holding memory) for
nobody: sp-convert's pool workers and sp-train's DataLoader workers alike (a neutral place: convert and train both
import it, neither imports the other).

Nothing tells a worker that its parent was killed with SIGKILL: a converter's pool workers went on converting the
shards already queued, then waited for more forever (issue 13: both workers of `sp-convert --workers 2` still wrote
shards 30 s after `kill -9`), and sp-train's DataLoader workers, blocked on a full result queue, were all alive 28
minutes after `kill -9` or SIGTERM of the trainer (issue 28). `watch_parent`, run first in each worker (a pool's
initializer, a DataLoader's `worker_init_fn`), installs three guards:

- Linux: `prctl(PR_SET_PDEATHSIG, SIGKILL)`: the kernel kills the worker when the process that forked it exits.
  With the fork start method that is the parent itself. With forkserver (used once polars is loaded) it is the
  forkserver, which would only exit when every worker has: each worker holds the forkserver's "alive" pipe, so
  this guard alone never fires there.
- A watcher thread that waits on the parent process itself (a pidfd on Linux >= 5.3, which names exactly that
  process: no pid reuse; elsewhere a poll of the pid every `POLL_S`) and ends the worker when it exits. This also
  ends idle workers blocked on a queue, and then the forkserver, whose pipe reaches EOF.
- `exit_if_orphaned`, for loops that can call it (between scenarios and before a converter writes a shard): leave
  when `os.getppid()` no longer returns the parent it started with (an orphan is re-parented to init or a
  subreaper): a cheap check that needs neither.

A worker that leaves writes nothing more; the temp file of a shard it was writing may stay behind, as after any
kill, and no reader looks at it.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
ORPHAN_EXIT_CODE = 1
POLL_S = 0.5  # where no pidfd can be had: how often the watcher looks for the parent

_parent_pid: int | None = None  # set in pool workers only: the in-process path never checks


def _set_parent_death_signal() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # no libc prctl: the other guards still apply
        pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _watch(parent_pid: int, pidfd: int | None) -> None:
    """Watcher thread: end this worker when the parent has exited."""
    if pidfd is not None:
        select.select([pidfd], [], [])  # a pidfd becomes readable when its process exits
    else:
        while _alive(parent_pid) and os.getppid() == _parent_pid:
            time.sleep(POLL_S)
    os._exit(ORPHAN_EXIT_CODE)


def watch_parent(parent_pid: int) -> None:
    """In a new worker: die with `parent_pid` (the converter, the trainer); leave at once if it is already gone."""
    global _parent_pid
    _parent_pid = os.getppid()
    _set_parent_death_signal()
    pidfd = None
    if hasattr(os, "pidfd_open"):
        with contextlib.suppress(OSError):  # an old kernel, or the parent already gone
            pidfd = os.pidfd_open(parent_pid)
    if not _alive(parent_pid):
        os._exit(ORPHAN_EXIT_CODE)
    threading.Thread(target=_watch, args=(parent_pid, pidfd), name="sp-watch-parent", daemon=True).start()
    exit_if_orphaned()


def exit_if_orphaned() -> None:
    """In a pool worker: leave (without writing anything) when the process that started it has died."""
    if _parent_pid is not None and os.getppid() != _parent_pid:
        os._exit(ORPHAN_EXIT_CODE)
