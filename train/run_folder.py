"""A run folder: everything needed to understand, continue or reuse a training run, in plain files.

    RUN/config.json        the effective configuration (every option, defaults included)
    RUN/environment.json   versions of Python, torch, numpy, this package, the git commit, the host
    RUN/metrics.csv        one row per logged step (losses, learning rate, momentum, throughput)
    RUN/checkpoints/step-000100.pt, RUN/checkpoints/last.pt
    RUN/summary.json       written at the end (steps, samples, skips, wall time)

Checkpoints are plain dicts of tensors and Python scalars, written to a temporary name and renamed, so a kill
never leaves a checkpoint that looks complete but is not; they load with `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

CHECKPOINT_FORMAT = "smartpretrain.checkpoint"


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


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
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

    def create(self, config: dict[str, Any]) -> None:
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(self.config_path, json.dumps(config, indent=2, sort_keys=True) + "\n")
        _atomic_write_text(self.path / "environment.json", json.dumps(environment(), indent=2) + "\n")

    def read_config(self) -> dict[str, Any]:
        if not self.exists():
            raise FileNotFoundError(f"{self.path} is not a run folder (no config.json)")
        return json.loads(self.config_path.read_text())

    def write_json(self, name: str, data: dict) -> None:
        _atomic_write_text(self.path / name, json.dumps(data, indent=2, sort_keys=True) + "\n")

    # -- metrics ------------------------------------------------------------------------------------------
    def log(self, row: dict[str, float | int | str]) -> None:
        """Append one metrics row (the header is written with the first row)."""
        new = not self.metrics_path.exists() or self.metrics_path.stat().st_size == 0
        with self.metrics_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)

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
        tmp = self.metrics_path.with_name(".metrics.csv.tmp")
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.metrics_path)

    # -- checkpoints --------------------------------------------------------------------------------------
    def save_checkpoint(self, state: dict[str, Any], step: int) -> Path:
        """Write `checkpoints/step-NNNNNN.pt` and point `last.pt` at the same content (both atomic)."""
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        state = {"format": CHECKPOINT_FORMAT, "step": int(step), **state}
        path = self.checkpoints / f"step-{step:06d}.pt"
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        torch.save(state, tmp)
        os.replace(tmp, path)
        last_tmp = self.checkpoints / f".last.pt.tmp-{os.getpid()}"
        try:
            os.link(path, last_tmp)
        except OSError:
            torch.save(state, last_tmp)
        os.replace(last_tmp, self.checkpoints / "last.pt")
        return path


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """A checkpoint file, or a run folder (its `checkpoints/last.pt`); refuses anything that is not one of ours."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "last.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a SmartPretrain checkpoint")
    return state
