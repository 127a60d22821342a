"""Seconds per step of a finished `make demo`, read from when each step's outputs were last written.

`time make demo` gives the total; this splits it without changing the Makefile: each step ends when its last
output is written, so a step's duration is the time between the previous step's last output and its own.

Usage: .venv/bin/python bench/demo_steps.py [DEMO_DIR] [--start EPOCH_SECONDS]
(--start: when `make demo` began, e.g. `date +%s` before it, so the first step has a duration too.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def newest(paths: list[Path]) -> float | None:
    """Latest modification time of any file under `paths` (None when none exists)."""
    times = [f.stat().st_mtime for p in paths if p.exists() for f in ([p] if p.is_file() else p.rglob("*"))
             if f.is_file()]
    return max(times) if times else None


def steps(demo: Path) -> list[tuple[str, list[Path]]]:
    runs = demo / "runs"
    return [
        ("generate AV2/AV1/WOMD native samples", [demo / "native"]),
        ("convert to shards (pre-training: complete tracks)", [demo / "shards"]),
        ("convert AV2 again with every track (fine-tuning, val)", [demo / "shards-all"]),
        ("validate, ls, shard statistics", [demo / "stats.md", demo / "stats"]),
        ("pre-train + reconstruction picture + export encoder", [runs / "pretrain", runs / "pretrain.log",
                                                                runs / "reconstruction.png", runs / "encoder.pt"]),
        ("fine-tune pre-trained and scratch (side by side)", [runs / "finetune-pretrained",
                                                             runs / "finetune-scratch"]),
        ("predict + PNGs", [runs / "predictions.parquet", runs / "predictions"]),
        ("eval (2 runs + constant velocity)", [runs / "eval.json"]),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demo", nargs="?", type=Path, default=Path("demo"))
    parser.add_argument("--start", type=float, default=None, help="epoch seconds when make demo started")
    args = parser.parse_args(argv)
    previous = args.start
    print("| step | seconds |\n|---|---|")
    for name, paths in steps(args.demo):
        end = newest(paths)
        if end is None:
            print(f"| {name} | missing |")
            continue
        print(f"| {name} | {'' if previous is None else f'{end - previous:.0f}'} |")
        previous = end
    return 0


if __name__ == "__main__":
    sys.exit(main())
