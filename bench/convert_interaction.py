"""INTERACTION conversion speed and size against the bare read of its native files, measured in one run.

Baseline (1.0x): per recording (or benchmark case file), reading its files and nothing more: `pyarrow.csv.read_csv`
of each track CSV and `lanelet2.io.load` of its map with the dataset's projector (UTM at origin 0, 0) — the least
any INTERACTION converter must do. Compared with it, on the same files:

  (c) our conversion work: `read_scenario` + `encode` (default codec) of every case of those files, the per-process
      caches emptied before each file so that its CSV parse and map parse are counted once per file, as in a run;
  (d) `convert_split` end to end (discover, read, validate, encode, tar, records, manifest) with 1 and 2 workers;
  (e) bytes: shard bytes vs the raw native bytes (track CSVs + maps), `--tracks complete` and `--tracks all`.

Sources: the real recording (../shared/data/real/interaction: 120 s, 59 cases under the default slicing) and
generated ones (`sp-convert sample interaction`: recordings of 8 cases, and the benchmark's train case files).
Timings are medians over `--repeats` interleaved repeats (min and max printed: the machine may be shared).

    .venv/bin/python bench/convert_interaction.py --n 200 --json bench/results/convert_interaction.json \
        --md bench/results/convert_interaction.md
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, bench_parser, loadavg, machine, median, table, write_json

TARGETS = {"workers2_vs_workers1": 1.8}
REAL = REPO / ".." / "shared" / "data" / "real" / "interaction"


def groups(items: list[str]) -> dict[tuple[str, ...], list[str]]:
    """The items by the files they read (a recording's track files, or one case file), in item order."""
    from smartpretrain.convert.interaction.layout import parse_item

    out: dict[tuple[str, ...], list[str]] = {}
    for item in items:
        parsed = parse_item(item)
        out.setdefault((*map(str, parsed.files), str(parsed.map_path)), []).append(item)
    return out


def bare_read(files: list[tuple[str, ...]]) -> None:
    import lanelet2
    import pyarrow.csv as pv
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    for group in files:
        for csv_path in group[:-1]:
            pv.read_csv(csv_path)
        lanelet2.io.load(group[-1], UtmProjector(Origin(0, 0)))


def conversion(by_file: dict[tuple[str, ...], list[str]], split: str, config) -> float:
    from smartpretrain.convert.interaction import lanelet_map, track_csv
    from smartpretrain.convert.interaction.read import read_scenario
    from smartpretrain.schema import encode

    seconds = 0.0
    for items in by_file.values():
        track_csv._CACHE.clear()
        lanelet_map._CACHE.clear()
        t0 = time.perf_counter()
        for item in items:
            encode(read_scenario(item, split, config)[0], config.codec)
        seconds += time.perf_counter() - t0
    return seconds


def full_convert(items: list[str], out_dir: Path, split: str, config, workers: int) -> tuple[float, dict]:
    from smartpretrain.convert.interaction import lanelet_map, track_csv
    from smartpretrain.convert.writer import convert_split

    if out_dir.exists():
        shutil.rmtree(out_dir)
    track_csv._CACHE.clear()
    lanelet_map._CACHE.clear()
    t0 = time.perf_counter()
    result = convert_split(items, out_dir, split, config, workers=workers, progress=False)
    return time.perf_counter() - t0, result.manifest


def raw_bytes(by_file: dict[tuple[str, ...], list[str]]) -> int:
    return sum(Path(p).stat().st_size for group in by_file for p in group)


def sources(tmp: Path, n: int) -> dict[str, tuple[str, list[str]]]:
    """name -> (split, items): the real recording where present, generated recordings and train case files."""
    from smartpretrain.convert.interaction.layout import discover
    from smartpretrain.convert.interaction.write import write_case_files, write_recordings

    out: dict[str, tuple[str, list[str]]] = {}
    if (REAL / "maps").is_dir():
        out["real recording"] = ("recorded", discover(REAL)["recorded"])
    write_recordings(tmp / "native", n, seed=1, progress=False)
    out["generated recordings"] = ("recorded", discover(tmp / "native" / "recorded_trackfiles")["recorded"])
    write_case_files(tmp / "native", n, seed=2, split="train", progress=False)
    out["generated train case files"] = ("train", discover(tmp / "native" / "train")["train"])
    return out


def measure(name: str, split: str, items: list[str], tmp: Path, repeats: int, shard_size: int) -> dict:
    from smartpretrain.convert.config import ConvertConfig

    config = ConvertConfig("interaction", shard_size=shard_size, track_filter="complete")
    config_all = ConvertConfig("interaction", shard_size=shard_size, track_filter="all")
    by_file = groups(items)
    files = list(by_file)
    bare_read(files[:1])  # imports and first-call costs out of the timings
    conversion(dict(list(by_file.items())[:1]), split, config)
    runs: dict[str, list[float]] = {"bare_read": [], "conversion": [], "convert_split_w1": [], "convert_split_w2": []}
    manifests = {}
    for rep in range(repeats):
        t0 = time.perf_counter()
        bare_read(files)
        runs["bare_read"].append(time.perf_counter() - t0)
        runs["conversion"].append(conversion(by_file, split, config))
        for workers in (1, 2):
            seconds, manifests[workers] = full_convert(items, tmp / f"out-w{workers}", split, config, workers)
            runs[f"convert_split_w{workers}"].append(seconds)
        print(f"  {name} repeat {rep + 1}/{repeats}: " + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in runs.items()),
              flush=True)
    _, manifest_all = full_convert(items, tmp / "out-all", split, config_all, 2)
    for manifest in (*manifests.values(), manifest_all):
        if manifest["counts"]["written"] != len(items):
            print(f"WARNING: {name}: {manifest['counts']} {manifest['skip_reasons']}")
    n = len(items)
    raw = raw_bytes(by_file)
    shards = {policy: sum(s["bytes"] for s in m["shards"]) for policy, m in (("complete", manifests[1]),
                                                                             ("all", manifest_all))}
    throughput = {w: n / median(runs[f"convert_split_w{w}"]) for w in (1, 2)}
    return {"split": split, "cases": n, "files": len(files), "seconds_total_per_repeat": runs,
            "ms_per_case_median": {k: 1e3 * median(v) / n for k, v in runs.items()},
            "ms_per_case_min": {k: 1e3 * min(v) / n for k, v in runs.items()},
            "ms_per_file_median": {k: 1e3 * median(v) / len(files) for k, v in runs.items()},
            "throughput_cases_per_s": {f"workers{w}": t for w, t in throughput.items()},
            "bytes": {"raw": raw, **{f"shards_{p}": b for p, b in shards.items()}},
            "ratios": {"conversion_vs_bare_read": median(runs["conversion"]) / median(runs["bare_read"]),
                       "convert_split_w1_vs_bare_read": median(runs["convert_split_w1"]) / median(runs["bare_read"]),
                       "workers2_vs_workers1": throughput[2] / throughput[1],
                       "shard_vs_raw_complete": shards["complete"] / raw, "shard_vs_raw_all": shards["all"] / raw}}


def report(results: dict[str, dict], info: dict, args) -> str:
    rows = []
    for name, r in results.items():
        ms, ratios = r["ms_per_case_median"], r["ratios"]
        rows.append([f"{name} ({r['cases']} cases, {r['files']} files)", f"{ms['bare_read']:.2f}",
                     f"{ms['conversion']:.2f}", f"{ratios['conversion_vs_bare_read']:.2f}x",
                     f"{ms['convert_split_w1']:.2f}", f"{ratios['convert_split_w1_vs_bare_read']:.2f}x",
                     f"{ratios['workers2_vs_workers1']:.2f}x",
                     f"{ratios['shard_vs_raw_complete']:.2f}x / {ratios['shard_vs_raw_all']:.2f}x"])
    head = ["source", "bare read ms/case", "(c) read+encode ms/case", "(c) vs bare", "(d) convert_split w1 ms/case",
            "(d) vs bare", "2 workers vs 1", "shard bytes vs raw complete / all"]
    lines = [
        "# INTERACTION conversion (bench/convert_interaction.py)",
        "",
        f"{info['date']}, {info['cpus_usable']} usable CPUs, python {info['python']}, load avg "
        f"{info['loadavg_at_start']} at start, {info['loadavg_at_end']} at end; medians of {args.repeats} "
        f"interleaved repeats; shard size {args.shard_size}.",
        "",
        "Baseline (1.0x): the bare read of each file's native data (pyarrow.csv.read_csv of its track CSVs + "
        "lanelet2.io.load of its map), once per recording or case file; per case = that time / the file's cases.",
        "",
        table(head, rows),
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--n", type=int, default=200, help="generated cases per layout (default 200)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shard-size", type=int, default=16)
    parser.add_argument("--json", type=Path, default=None, help="write the figures here as JSON")
    parser.add_argument("--md", type=Path, default=None, help="write the table here as Markdown")
    args = parser.parse_args(argv)
    info = machine()
    print(f"convert_interaction: n={args.n}, repeats={args.repeats}, shard size {args.shard_size}; "
          f"load avg {info['loadavg_at_start']}")
    with tempfile.TemporaryDirectory(prefix="bench-convert-interaction-") as tmp_name:
        tmp = Path(tmp_name)
        results = {name: measure(name, split, items, tmp / f"run-{k}", args.repeats, args.shard_size)
                   for k, (name, (split, items)) in enumerate(sources(tmp, args.n).items())}
    info["loadavg_at_end"] = loadavg()
    text = report(results, info, args)
    print()
    print(text)
    write_json(args.json, {"benchmark": "convert_interaction", "machine": info,
                           "settings": {"n": args.n, "repeats": args.repeats, "shard_size": args.shard_size},
                           "results": results, "targets": TARGETS})
    if args.md is not None:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(text)
        print(f"table written to {args.md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
