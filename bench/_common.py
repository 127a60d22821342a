"""Small helpers shared by the bench scripts: their command line, machine description, medians, tables, JSON output.

The scripts run as `python bench/<name>.py`, so Python puts bench/ first on sys.path and `from _common import ...`
works without touching sys.path.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path


def bench_parser(doc: str | None) -> argparse.ArgumentParser:
    """The command line every bench script starts from: its module docstring as the help, defaults shown."""
    class Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
        pass

    return argparse.ArgumentParser(description=doc, formatter_class=Formatter)


def loadavg() -> list[float]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return [round(x, 2) for x in load]


def machine() -> dict:
    return {
        "date": datetime.date.today().isoformat(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "loadavg_at_start": loadavg(),
        "sources_sha256": sources(),
    }


REPO = Path(__file__).resolve().parent.parent
MEASURED_SOURCES = ("convert/argoverse2/read.py", "convert/argoverse1/read.py", "convert/waymo/read.py",
                    "convert/waymo/wire.py", "convert/waymo/track_states.py", "convert/waymo/map_features.py",
                    "convert/waymo/signals.py", "convert/assemble.py", "convert/map_builder.py",
                    "convert/geometry.py", "convert/tracks.py", "convert/writer.py", "schema/codec.py",
                    "schema/validate.py")


def sources() -> dict[str, str]:
    """Short sha256 of each measured source file, so figures can be matched to the code that produced them."""
    out = {}
    for rel in MEASURED_SOURCES:
        path = REPO / rel
        out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()[:12] if path.is_file() else "missing"
    return out


def median(values: list[float]) -> float:
    return float(statistics.median(values))


def table(headers: list[str], rows: list[list], title: str = "") -> str:
    """A plain fixed-width table; floats are formatted by the caller."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = [title] if title else []
    for n, row in enumerate(cells):
        pairs = enumerate(zip(row, widths, strict=True))
        padded = (c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in pairs)
        lines.append("  ".join(padded))
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def write_json(path: Path | None, figures: dict) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"\nfigures written to {path}")


def time_conversion(dataset: str, items: list, split: str, config) -> tuple[float, float]:
    """Seconds spent in the dataset's read_scenario and in encode over the items (the conversion work)."""
    from smartpretrain.convert.datasets import get_dataset
    from smartpretrain.schema import encode

    read = get_dataset(dataset).read
    t_read = t_encode = 0.0
    for item in items:
        t0 = time.perf_counter()
        scenario, _ = read(str(item), split, config)
        t1 = time.perf_counter()
        encode(scenario, config.codec)
        t_encode += time.perf_counter() - t1
        t_read += t1 - t0
    return t_read, t_encode

