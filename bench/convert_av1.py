"""Argoverse 1 conversion speed and size against the bare polars CSV read of the same files, in one run.

Baseline (1.0x): `polars.read_csv` of each sequence CSV (nothing else). Compared with it, warm cache, city maps
parsed once before timing (a worker parses each city once; its cost is printed apart):

  (a) generated sequences: N `write_sample` CSVs with their generated city maps;
  (b) the real CSVs (shared/data/real/argoverse1) with a generated lattice map covering both cities;
  for each: read_scenario + encode per sequence vs the bare read; convert_split with 1 and 2 workers (generated
  set); shard bytes vs raw CSV bytes (`--tracks complete` and `all`).

This script reads CSVs with polars for the baseline, and a process that used polars must not fork workers, so
the convert_split runs happen in a fresh child process each, as `sp-convert` runs them (timed inside the child).

    .venv/bin/python bench/convert_av1.py --n 200 --json /tmp/convert_av1.json
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, bench_parser, loadavg, machine, median, table, time_conversion, write_json

REAL_CSVS = REPO / ".." / "shared" / "data" / "real" / "argoverse1" / "train" / "data"
TARGETS = {"conversion_vs_csv_read": 5.0, "workers2_vs_workers1": 1.8}
SPLIT = "train"


def bare_read(items: list[str]) -> None:
    import polars as pl

    for item in items:
        pl.read_csv(item)


_CHILD = """
import json, sys, time
from pathlib import Path
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
items, out_dir, config, workers = json.load(open(sys.argv[1]))
t0 = time.perf_counter()
result = convert_split(items, Path(out_dir), "train", ConvertConfig(**config), workers=workers, progress=False)
print(json.dumps({"seconds": time.perf_counter() - t0, "manifest": result.manifest}))
"""


_PRELOAD_CHILD = """
import sys, time
from pathlib import Path
from smartpretrain.convert.argoverse1.map_cache import preload_city_maps
t0 = time.perf_counter()
preload_city_maps(Path(sys.argv[1]))
print(time.perf_counter() - t0)
"""


def preload_seconds(map_dir: Path) -> float:
    """`preload_city_maps` (the parent's parse before a multi-worker run: cities in parallel) in a fresh process
    without polars, as `sp-convert` runs it."""
    done = subprocess.run([sys.executable, "-c", _PRELOAD_CHILD, str(map_dir)], capture_output=True, text=True,
                          check=True)
    return float(done.stdout.strip().splitlines()[-1])


def full_convert(items: list[str], out_dir: Path, config, workers: int) -> tuple[float, dict]:
    """convert_split timed in a fresh process, as `sp-convert` runs it: the parent never loads polars, so workers
    fork and inherit the city maps the parent parsed once (workers=1 parses them in-process, also once)."""
    if out_dir.exists():
        shutil.rmtree(out_dir)
    spec = out_dir.with_suffix(".json")
    options = {k: v for k, v in dataclasses.asdict(config).items()}
    spec.write_text(json.dumps([items, str(out_dir), options, workers]))
    done = subprocess.run([sys.executable, "-c", _CHILD, str(spec)], capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"convert_split child failed:\n{done.stderr[-3000:]}")
    report = json.loads(done.stdout.strip().splitlines()[-1])
    return report["seconds"], report["manifest"]


def make_config(map_dir: Path, tracks: str, shard_size: int):
    from smartpretrain.convert.argoverse1.city_map import map_fingerprint
    from smartpretrain.convert.config import ConvertConfig

    return ConvertConfig("argoverse1", shard_size=shard_size, track_filter=tracks, map_radius_m=100.0,
                         map_dir=str(map_dir), map_fingerprint=map_fingerprint(map_dir))


def measure(name: str, items: list[str], map_dir: Path, repeats: int) -> dict:
    from smartpretrain.convert.argoverse1.map_cache import load_city_map
    from smartpretrain.convert.argoverse1.write import CITY_MAP_FILES

    config = make_config(map_dir, "complete", 16)
    t0 = time.perf_counter()
    for city in CITY_MAP_FILES:
        load_city_map(map_dir, city)
    parse_s = time.perf_counter() - t0
    for item in items:
        Path(item).read_bytes()
    bare_read(items[:3])
    time_conversion("argoverse1", items[:3], SPLIT, config)
    runs: dict[str, list[float]] = {"csv_read": [], "read_scenario": [], "encode": [], "conversion": []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        bare_read(items)
        runs["csv_read"].append(time.perf_counter() - t0)
        t_read, t_encode = time_conversion("argoverse1", items, SPLIT, config)
        runs["read_scenario"].append(t_read)
        runs["encode"].append(t_encode)
        runs["conversion"].append(t_read + t_encode)
    ms = {k: 1e3 * median(v) / len(items) for k, v in runs.items()}
    return {"name": name, "n": len(items), "map_parse_s": parse_s, "ms_per_sequence": ms,
            "conversion_vs_csv_read": ms["conversion"] / ms["csv_read"], "runs": runs}


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--n", type=int, default=200, help="generated sequences (default 200)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shard-size", type=int, default=16)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    from smartpretrain.convert.argoverse1.write import write_lattice_maps, write_sample

    info = machine()
    print(f"convert_av1: N={args.n} generated sequences (seed {args.seed}) + real CSVs from {REAL_CSVS}; "
          f"repeats={args.repeats} (median)")
    print(f"machine: {info['cpus_usable']} usable CPUs, python {info['python']}, load avg {info['loadavg_at_start']}")
    figures: dict = {"benchmark": "convert_av1", "machine": info, "settings": vars(args) | {"json": str(args.json)}}
    with tempfile.TemporaryDirectory(prefix="bench-convert-av1-") as tmp_name:
        tmp = Path(tmp_name)
        t0 = time.perf_counter()
        items = [str(p) for p in write_sample(tmp / "gen", args.n, args.seed, progress=False)]
        print(f"write_sample: {time.perf_counter() - t0:.1f} s")
        results = [measure("generated", items, tmp / "gen" / "maps", args.repeats)]
        real = sorted(str(p) for p in REAL_CSVS.glob("*.csv")) if REAL_CSVS.is_dir() else []
        if real:
            lattice = write_lattice_maps(tmp / "lattice")
            results.append(measure("real CSVs + lattice map", real, lattice, args.repeats))

        throughput, manifests = {}, {}
        parse_s = results[0]["map_parse_s"]
        preload_s = median([preload_seconds(tmp / "gen" / "maps") for _ in range(args.repeats)])
        for workers in (1, 2):
            times = []
            for _ in range(args.repeats):
                seconds, manifests[workers] = full_convert(items, tmp / f"out-w{workers}",
                                                           make_config(tmp / "gen" / "maps", "complete",
                                                                       args.shard_size), workers)
                times.append(seconds)
            throughput[workers] = len(items) / median(times)
        _, manifest_all = full_convert(items, tmp / "out-all", make_config(tmp / "gen" / "maps", "all",
                                                                           args.shard_size), 2)
        raw = sum(Path(p).stat().st_size for p in items)
        maps_bytes = sum(p.stat().st_size for p in (tmp / "gen" / "maps").glob("*.xml"))

    for w, manifest in manifests.items():
        if manifest["counts"]["written"] != len(items):
            print(f"WARNING: workers={w}: {manifest['counts']} {manifest['skip_reasons']}")
    rows = []
    for r in results:
        ms = r["ms_per_sequence"]
        rows.append([r["name"], r["n"], f"{ms['csv_read']:.2f}", f"{ms['read_scenario']:.2f}", f"{ms['encode']:.2f}",
                     f"{ms['conversion']:.2f}", f"{r['conversion_vs_csv_read']:.2f}x", f"{r['map_parse_s']:.2f}"])
    print()
    print(table(["set", "N", "csv read ms", "read_scenario ms", "encode ms", "conversion ms", "vs csv read",
                 "map parse s (once)"], rows, "Per sequence (median of repeats)"))
    print()
    # The maps are parsed once per run: in-process, city after city, with 1 worker; in the parent, cities in
    # parallel, before the workers fork (they inherit them) with 2. A cost that a full split (205k sequences)
    # spreads thin. Also show the rate without it.
    map_s = {1: parse_s, 2: preload_s}
    steady = {w: len(items) / max(len(items) / throughput[w] - map_s[w], 1e-9) for w in (1, 2)}
    print(table(["convert_split", "sequences/s (wall)", "vs 1 worker", "without the map parse", "vs 1 worker"],
                [[f"workers={w}", f"{throughput[w]:.1f}", f"{throughput[w] / throughput[1]:.2f}x",
                  f"{steady[w]:.1f}", f"{steady[w] / steady[1]:.2f}x"] for w in (1, 2)],
                f"Throughput, generated set (each run parses the city maps once: {parse_s:.2f} s in turn with 1 "
                f"worker, {preload_s:.2f} s in parallel before 2 workers fork)"))
    figures["map_parse_s"] = {"serial": parse_s, "parallel_preload": preload_s}
    figures["steady_workers2_vs_workers1"] = steady[2] / steady[1]
    shard = {k: sum(s["bytes"] for s in m["shards"]) for k, m in (("complete", manifests[1]), ("all", manifest_all))}
    print()
    print(table(["bytes", "MiB", "vs raw CSV"], [
        ["raw CSVs", f"{raw / 2**20:.2f}", "1.000x"],
        ["shards --tracks complete", f"{shard['complete'] / 2**20:.2f}", f"{shard['complete'] / raw:.3f}x"],
        ["shards --tracks all", f"{shard['all'] / 2**20:.2f}", f"{shard['all'] / raw:.3f}x"],
        ["(city maps XML, shared by all)", f"{maps_bytes / 2**20:.2f}", ""],
    ], "Size, generated set"))
    ratios = {f"conversion_vs_csv_read[{r['name']}]": r["conversion_vs_csv_read"] for r in results}
    ratios["workers2_vs_workers1"] = throughput[2] / throughput[1]
    checks = [(k, v, "<=", TARGETS["conversion_vs_csv_read"]) for k, v in ratios.items() if k.startswith("conv")]
    checks.append(("workers2_vs_workers1", ratios["workers2_vs_workers1"], ">=", TARGETS["workers2_vs_workers1"]))
    print()
    print(table(["ratio", "measured", "target", ""],
                [[k, f"{v:.2f}x", f"{op} {t}x", "met" if (v <= t if op == "<=" else v >= t) else "NOT MET"]
                 for k, v, op, t in checks], "Targets"))
    info["loadavg_at_end"] = loadavg()
    print(f"load avg at start {info['loadavg_at_start']}, at end {info['loadavg_at_end']}")
    figures.update({"results": results, "throughput_sequences_per_s": throughput, "ratios": ratios,
                    "bytes": {"raw_csv": raw, "shards": shard, "maps_xml": maps_bytes}, "targets": TARGETS})
    write_json(args.json, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
