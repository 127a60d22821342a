"""A run folder: everything needed to understand, continue or reuse a training run, in plain files.

    RUN/config.json        the effective configuration (every option, defaults included)
    RUN/environment.json   versions of Python, torch, numpy, this package, the git commit, the host
    RUN/metrics.csv        one row per logged step (losses, learning rate, momentum, throughput)
    RUN/checkpoints/step-000100.pt, RUN/checkpoints/last.pt
    RUN/summary.json       written at the end (steps, samples, skips, wall time)

Checkpoints are plain dicts of tensors and Python scalars, written to a temporary name and renamed, so a kill
never leaves a checkpoint that looks complete but is not; they load with `torch.load(weights_only=True)`. A file
damaged later (a truncated copy, a full disk) is named in the error; when it is `last.pt`, the newest intact
`step-*.pt` is used instead, with a warning naming both. A write that fails (a full disk) removes its temporary
file and names the file and the filesystem; temporary files a killed writer left behind are removed when the
run is resumed or started again (`remove_stale_temporaries`). Problems with a folder or a checkpoint raise
`RunFolderError`, whose message names the path and the reason (the CLI prints it as one line).
"""

from __future__ import annotations

import csv
import json
import os
import pickle
import platform
import subprocess
import sys
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from smartpretrain.schema.setio import describe_os_error

CHECKPOINT_FORMAT = "smartpretrain.checkpoint"


class RunFolderError(Exception):
    """A run folder or checkpoint that cannot be used as asked; the message names the path and the reason."""


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


def environment() -> dict[str, str]:
    """What produced the run: enough to reproduce it or to explain why it differs."""
    def version(package: str) -> str:
        try:
            return metadata.version(package)
        except metadata.PackageNotFoundError:
            return "not installed"

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                                cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "torch": torch.__version__,
        "cuda": str(torch.version.cuda) if torch.cuda.is_available() else "none",
        "numpy": np.__version__,
        "smartpretrain": version("smartpretrain"),
        "webdataset": version("webdataset"),
        "git_commit": commit or "unknown",
        "host": platform.node(),
    }


TEMPORARY_MARK = ".tmp"  # in the names of files being written: `.NAME.tmp-PID` (never a complete file)


@contextmanager
def writing(path: Path, tmp: Path | None = None) -> Iterator[None]:
    """A write of `path` (through `tmp`): an OSError (a full disk, a folder that vanished) removes `tmp` and
    becomes a RunFolderError naming `path` and, for a full disk, the filesystem and what is left on it."""
    try:
        yield
    except OSError as exc:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise RunFolderError(describe_os_error(exc, path, writing=True)) from exc


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with writing(path, tmp):
        tmp.write_text(text)
        os.replace(tmp, path)


def _save_tensors(state: dict[str, Any], tmp: Path, path: Path) -> None:
    """torch.save through a Python file, so that a full disk is an OSError of the write (torch's own file writer
    turns it into a RuntimeError that names no file), then the rename to `path`."""
    with writing(path, tmp):
        with open(tmp, "wb") as handle:
            torch.save(state, handle)
        os.replace(tmp, path)


class RunFolder:
    """Creates and reads one run folder; only rank 0 writes (callers guard with `is_main`)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.checkpoints = self.path / "checkpoints"

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.csv"

    def exists(self) -> bool:
        return self.config_path.is_file()

    def checkpoint_files(self) -> list[Path]:
        """`last.pt` (if present), then `step-*.pt` newest first: the order in which a resume tries them."""
        if not self.checkpoints.is_dir():
            return []
        steps = sorted(self.checkpoints.glob("step-*.pt"), reverse=True)
        last = self.checkpoints / "last.pt"
        return ([last] if last.is_file() else []) + steps

    def has_checkpoint(self) -> bool:
        return bool(self.checkpoint_files())

    def remove_stale_temporaries(self) -> list[Path]:
        """Remove the temporary files (`.NAME.tmp-PID`, `.metrics.csv.tmp`) a killed or failed writer left in
        the folder and in checkpoints/ (only one process writes a run folder: none of them is being written now);
        returns what was removed, for the caller to say."""
        removed = []
        for folder in (self.path, self.checkpoints):
            if not folder.is_dir():
                continue
            for stale in sorted({*folder.glob(f".*{TEMPORARY_MARK}*"), *folder.glob(".write-check-*")}):
                if stale.is_file():
                    stale.unlink(missing_ok=True)
                    removed.append(stale)
        return removed

    def prepare(self) -> None:
        """Create the folder (and checkpoints/) and check that it takes files, before any work is done: a path that
        is a file, a read-only folder or a place like /proc fails here with one clear `RunFolderError`."""
        if self.path.exists() and not self.path.is_dir():
            raise RunFolderError(f"{self.path}: is a file, not a folder (a run folder must be a folder)")
        try:
            self.checkpoints.mkdir(parents=True, exist_ok=True)
            probe = self.path / f".write-check-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise RunFolderError(f"{self.path}: cannot write a run folder here ({exc.strerror or exc})") from exc

    def create(self, config: dict[str, Any]) -> None:
        """Start a run here: config and environment (re)written, metrics and summary of an earlier attempt that
        left no checkpoint removed (callers refuse folders whose run has checkpoints)."""
        self.prepare()
        for stale in (self.metrics_path, self.path / "summary.json"):
            stale.unlink(missing_ok=True)
        _atomic_write_text(self.config_path, json.dumps(config, indent=2, sort_keys=True) + "\n")
        _atomic_write_text(self.path / "environment.json", json.dumps(environment(), indent=2) + "\n")

    def read_config(self) -> dict[str, Any]:
        if not self.exists():
            raise RunFolderError(f"{self.path}: not a run folder (no config.json)")
        return json.loads(self.config_path.read_text())

    def write_json(self, name: str, data: dict) -> None:
        _atomic_write_text(self.path / name, json.dumps(data, indent=2, sort_keys=True) + "\n")

    # -- metrics ------------------------------------------------------------------------------------------
    def log(self, row: dict[str, float | int | str]) -> None:
        """Append one metrics row (the header is written with the first row). A row with columns the file lacks
        (the first probe row, a run resumed by a version that logs more) rewrites the file with the union of both;
        a row with fewer (training rows between probe rows) leaves the other cells empty."""
        with writing(self.metrics_path):
            self._log(row)

    def _log(self, row: dict[str, float | int | str]) -> None:
        new = not self.metrics_path.exists() or self.metrics_path.stat().st_size == 0
        fields = list(row)
        if not new:
            with self.metrics_path.open(newline="") as f:
                header = next(csv.reader(f), [])
            if not set(row) <= set(header):
                rows = self.metrics()
                fields = header + [k for k in row if k not in header]
                self._rewrite_metrics([*rows, row], fields)
                return
            fields = header  # a row with fewer columns (a probe row, a training row after one): empty cells
        with self.metrics_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields, restval="")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def _rewrite_metrics(self, rows: list[dict], fields: list[str]) -> None:
        tmp = self.metrics_path.with_name(".metrics.csv.tmp")
        with writing(self.metrics_path, tmp):
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields, restval="")
                writer.writeheader()
                writer.writerows(rows)
            os.replace(tmp, self.metrics_path)

    def metrics(self) -> list[dict[str, str]]:
        if not self.metrics_path.exists():
            return []
        with self.metrics_path.open(newline="") as f:
            return list(csv.DictReader(f))

    def truncate_metrics(self, after_step: int) -> None:
        """Drop rows logged after `after_step` (a resumed run logs those steps again)."""
        rows = [r for r in self.metrics() if int(r["step"]) <= after_step]
        if not rows:
            self.metrics_path.unlink(missing_ok=True)
            return
        self._rewrite_metrics(rows, list(rows[0]))

    # -- checkpoints --------------------------------------------------------------------------------------
    def save_checkpoint(self, state: dict[str, Any], step: int) -> Path:
        """Write `checkpoints/step-NNNNNN.pt` and point `last.pt` at the same content (both atomic)."""
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        state = {"format": CHECKPOINT_FORMAT, "step": int(step), **state}
        path = self.checkpoints / f"step-{step:06d}.pt"
        _save_tensors(state, path.with_name(f".{path.name}{TEMPORARY_MARK}-{os.getpid()}"), path)
        last = self.checkpoints / "last.pt"
        last_tmp = self.checkpoints / f".last.pt{TEMPORARY_MARK}-{os.getpid()}"
        last_tmp.unlink(missing_ok=True)
        try:
            os.link(path, last_tmp)
        except OSError:
            _save_tensors(state, last_tmp, last)
            return path
        with writing(last, last_tmp):
            os.replace(last_tmp, last)
        return path


def run_folder_of(run: Path | str) -> Path:
    """The run folder of a run folder or of one of its checkpoint files (RUN/checkpoints/x.pt)."""
    run = Path(run)
    return run if run.is_dir() else run.parent.parent


def load_tensors(path: Path, what: str) -> Any:
    """`torch.load(weights_only=True)` of a file this package wrote (a checkpoint, an encoder file); a truncated,
    damaged or foreign file raises RunFolderError naming it (torch's own message names no file)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        reason = reason.split(". ")[0]  # torch's zip errors go on with advice about corrupted files
        raise RunFolderError(f"{path}: not a readable {what} (truncated or damaged?): {reason}") from exc


def read_checkpoint(path: Path | str) -> dict[str, Any]:
    """One checkpoint file (plain tensors only: `weights_only=True`); a missing, damaged or foreign file raises
    `RunFolderError` naming it (torch's own message, e.g. "failed finding central directory", names no file)."""
    path = Path(path)
    if not path.is_file():
        raise RunFolderError(f"{path}: no checkpoint there")
    state = load_tensors(path, "checkpoint")
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise RunFolderError(f"{path}: not a SmartPretrain checkpoint")
    return state


def load_checkpoint(path: Path | str, warn: Callable[[str], None] = _warn) -> dict[str, Any]:
    """A checkpoint file, or a run folder (its `checkpoints/last.pt`). When `last.pt` is missing or damaged, the
    newest intact `step-*.pt` beside it is used and `warn` is told which files (an explicitly named step file has
    no fallback: that one was asked for)."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "last.pt"
    if path.name != "last.pt":
        return read_checkpoint(path)
    candidates = [p for p in RunFolder(path.parent.parent).checkpoint_files() if p != path]
    try:
        return read_checkpoint(path)
    except RunFolderError as exc:
        if not candidates:
            raise
        first_error = exc
    for candidate in candidates:
        try:
            state = read_checkpoint(candidate)
        except RunFolderError:
            continue
        warn(f"{first_error}; using {candidate} instead (the newest intact checkpoint, step {state['step']})")
        return state
    raise RunFolderError(f"{first_error}; and no intact step-*.pt beside it in {path.parent}")
