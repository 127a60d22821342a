"""Lyft conversion speed and size against the bare zarr read of the same rows, measured in one run.

Baseline (1.0x): for each scene, read its rows of the four arrays with zarr (the scene row, its frames, the agent
and light-face rows the frames index) — the least any Lyft converter must do. Compared with it, on the same scenes:

  (c) our conversion work: `read_scenario` + `encode` (default codec), `--cut benchmark` (150 steps) and `--cut
      scene` (248), on N generated scenes (`sp-convert sample lyft`) and on the real scene (repeated
      `--real-repeats` times; its map is l5kit's mock, so no map work);
  (d) `convert_split` end to end (read, validate, encode, tar, records, manifest) with 1 and 2 workers;
  (e) bytes: shard bytes vs the zarr's bytes, `--tracks complete` and `--tracks all`;
  the semantic map's parse (once per process) is timed on its own.

Timings are medians over `--repeats` interleaved repeats (min and max printed: the machine may be shared).

    .venv/bin/python bench/convert_lyft.py --n 40 --out-dir bench/results
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from _common import REPO, bench_parser, loadavg, machine, median, table, time_conversion, write_json

SPLIT = "train"
REAL = REPO / ".." / "shared" / "data" / "real" / "lyft"


def bare_read(items: list[str]) -> None:
    import zarr
    from smartpretrain.convert.lyft.zarr_source import parse_item

    groups: dict[Path, object] = {}
    for item in items:
        path, index = parse_item(item)
        group = groups.get(path) or groups.setdefault(path, zarr.open_group(str(path), mode="r"))
        scene = group["scenes"][index]
        frames = group["frames"][slice(*scene["frame_index_interval"])]
        group["agents"][frames["agent_index_interval"][0, 0]:frames["agent_index_interval"][-1, 1]]
        faces = frames["traffic_light_faces_index_interval"]
        group["traffic_light_faces"][faces[0, 0]:faces[-1, 1]]


def config(map_path: Path, cut: str, tracks: str = "complete", shard_size: int = 8):
    from smartpretrain.convert.config import ConvertConfig

    return ConvertConfig("lyft", horizon=250, track_filter=tracks, shard_size=shard_size, map_path=str(map_path),
                         cut=cut)


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def full_convert(items: list[str], out: Path, cfg, workers: int) -> tuple[float, dict]:
    from smartpretrain.convert.writer import convert_split

    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    result = convert_split(items, out, SPLIT, cfg, workers=workers, progress=False)
    return time.perf_counter() - t0, result.manifest


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--n", type=int, default=40, help="generated scenes")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--real-repeats", type=int, default=20, help="conversions of the real scene per repeat")
    parser.add_argument("--out-dir", type=Path, default=None, help="write convert_lyft.{json,md} here")
    args = parser.parse_args(argv)

    from smartpretrain.convert.lyft.map_cache import load_map
    from smartpretrain.convert.lyft.write import write_sample
    from smartpretrain.convert.lyft.zarr_source import discover

    info = machine()
    print(f"convert_lyft: N={args.n} generated scenes, repeats={args.repeats} (median); load avg "
          f"{info['loadavg_at_start']}")
    with tempfile.TemporaryDirectory(prefix="bench-convert-lyft-") as tmp_name:
        tmp = Path(tmp_name)
        zarr_path, map_path, _ = write_sample(tmp / "native", args.n, 0, split=SPLIT, progress=False)
        items = discover(zarr_path)[SPLIT]
        t0 = time.perf_counter()
        lyft_map = load_map(map_path, None)
        map_parse = time.perf_counter() - t0
        real_items = discover(REAL / "single_scene.zarr")["single_scene"] * args.real_repeats \
            if (REAL / "single_scene.zarr").is_dir() else []
        configs = {cut: config(map_path, cut) for cut in ("benchmark", "scene")}
        real_config = config(REAL / "semantic_map_mock.pb", "benchmark")
        bare_read(items[:2])
        for cfg in configs.values():  # imports and first calls out of the timings
            time_conversion("lyft", items[:2], SPLIT, cfg)
        runs: dict[str, list[float]] = {k: [] for k in ("bare", "benchmark", "scene", "real_bare", "real",
                                                       "split_w1", "split_w2")}
        manifests = {}
        for rep in range(args.repeats):
            runs["bare"].append(_timed(lambda: bare_read(items)))
            for cut, cfg in configs.items():
                runs[cut].append(sum(time_conversion("lyft", items, SPLIT, cfg)))
            if real_items:
                runs["real_bare"].append(_timed(lambda: bare_read(real_items)))
                runs["real"].append(sum(time_conversion("lyft", real_items, "single_scene", real_config)))
            for workers in (1, 2):
                seconds, manifests[f"w{workers}"] = full_convert(items, tmp / f"out{workers}", configs["benchmark"],
                                                                 workers)
                runs[f"split_w{workers}"].append(seconds)
            print(f"  repeat {rep + 1}: " + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in runs.items() if v),
                  flush=True)
        _, manifest_all = full_convert(items, tmp / "out-all", config(map_path, "benchmark", "all"), 2)
        raw = folder_bytes(zarr_path)
        lanes = lyft_map.num_lanes

    n = len(items)
    ms = {k: 1e3 * median(v) / (len(real_items) if k.startswith("real") else n) for k, v in runs.items() if v}
    ratios = {"benchmark_vs_bare": ms["benchmark"] / ms["bare"], "scene_vs_bare": ms["scene"] / ms["bare"],
              "workers2_vs_workers1": median(runs["split_w1"]) / median(runs["split_w2"]),
              "shard_vs_raw_complete": sum(s["bytes"] for s in manifests["w1"]["shards"]) / raw,
              "shard_vs_raw_all": sum(s["bytes"] for s in manifest_all["shards"]) / raw}
    if "real" in ms:
        ratios["real_vs_bare"] = ms["real"] / ms["real_bare"]
    rows = [["bare zarr read (baseline)", f"{ms['bare']:.2f}", "1.00x"],
            ["read_scenario + encode, --cut benchmark", f"{ms['benchmark']:.2f}",
             f"{ratios['benchmark_vs_bare']:.2f}x"],
            ["read_scenario + encode, --cut scene", f"{ms['scene']:.2f}", f"{ratios['scene_vs_bare']:.2f}x"],
            ["convert_split, 1 worker", f"{1e3 * median(runs['split_w1']) / n:.2f}",
             f"{1e3 * median(runs['split_w1']) / n / ms['bare']:.2f}x"],
            ["convert_split, 2 workers", f"{1e3 * median(runs['split_w2']) / n:.2f}",
             f"{1e3 * median(runs['split_w2']) / n / ms['bare']:.2f}x"]]
    if "real" in ms:
        rows += [["real scene: bare zarr read", f"{ms['real_bare']:.2f}", "1.00x"],
                 ["real scene: read_scenario + encode", f"{ms['real']:.2f}", f"{ratios['real_vs_bare']:.2f}x"]]
    text = table(["per scene", "ms", "vs bare read"], rows, title=f"Lyft conversion, {n} generated scenes")
    text += (f"\n\n2 workers vs 1: {ratios['workers2_vs_workers1']:.2f}x; shard bytes vs zarr bytes: complete "
             f"{ratios['shard_vs_raw_complete']:.2f}x, all {ratios['shard_vs_raw_all']:.2f}x; map parse "
             f"{1e3 * map_parse:.0f} ms once ({lanes} lanes); load avg at end {loadavg()}")
    print("\n" + text)
    figures = {"machine": info, "n": n, "ms_per_scene": ms, "ratios": ratios, "map_parse_ms": 1e3 * map_parse,
               "map_lanes": lanes, "runs_s": runs, "loadavg_at_end": loadavg()}
    if args.out_dir is not None:
        write_json(args.out_dir / "convert_lyft.json", figures)
        (args.out_dir / "convert_lyft.md").write_text(f"# bench/convert_lyft.py\n\n```\n{text}\n```\n")
    return 0


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    raise SystemExit(main())
