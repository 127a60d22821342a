"""ShardStream and ScenarioDataset side by side with the peer loaders, on the same scenarios decoded to the same
arrays: LitData's StreamingDataset over the same msgpack records, mosaicml-streaming's MDS, plain webdataset over
the same tars. Local files and HTTP (a server in another process), 0 and 2 DataLoader workers, several epochs (over
HTTP the first epoch is cold, the later ones read each loader's local cache), repeats interleaved. Every loader's
epoch is first checked against `decode()` of the stored records, field by field. Ratios are ShardStream's (and
ScenarioDataset's) scenarios/s over the fastest peer's in the same mode of the same run: the target is ≥ 1.0x.

Usage: .venv/bin/python bench/stream_peers.py [--distinct 200] [--scenarios 2000] [--repeats 5] [--epochs 3]
Data: `sp-convert sample argoverse2` + `sp-convert argoverse2 --tracks all` of --distinct scenes, re-packed as
--scenarios copies with new ids (--distinct 2000: all of them generated; ~1 s a scene on 2 cores).
Peers (installed into the venv only, never project dependencies):
  .venv/bin/pip install torch==2.13.0 litdata mosaicml-streaming webdataset
A peer that is not installed is skipped with a message (mosaicml-streaming has no http(s) remote: local only).
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from _common import bench_parser, loadavg, machine
from smartpretrain.schema import SCHEMA_VERSION
from smartpretrain.schema.codec import DEFAULT_CODEC, decode
from smartpretrain.schema.scenario import ARRAY_FIELDS, Scenario
from smartpretrain.schema.setio import SetWriter
from smartpretrain.schema.shards import iter_scenarios
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.train.data.scenarios import ScenarioDataset
from smartpretrain.train.data.stream import ShardStream
from torch.utils.data import DataLoader, IterableDataset

REPO = Path(__file__).resolve().parent.parent
BATCH = 32


# -- data ---------------------------------------------------------------------------------------------------------
def make_data(work: Path, distinct: int, scenarios: int, shard_size: int) -> tuple[Path, list[bytes]]:
    """Our set (the converter's records re-keyed as copies) and every record's bytes in stored order."""
    conv = work / "conv" / "argoverse2" / "train"
    if not (conv / "manifest.json").exists():
        tool = str(Path(sys.executable).with_name("sp-convert"))
        subprocess.run([tool, "sample", "argoverse2", "--out", str(work / "native"), "--scenarios", str(distinct),
                        "--seed", "0", "-q"], check=True)
        subprocess.run([tool, "argoverse2", str(work / "native"), "--out", str(work / "conv"), "--tracks", "all",
                        "--workers", "2", "-q"], check=True)
    ours = work / "www" / "ours"
    if not (ours / "manifest.json").exists():
        shutil.rmtree(ours, ignore_errors=True)
        base = [s.scenario for s in iter_scenarios(conv)]
        from smartpretrain.schema.codec import encode

        writer = SetWriter(ours, shard_size)
        for n in range(scenarios):
            copy = dataclasses.replace(base[n % len(base)], scenario_id=f"copy-{n:05d}")
            writer.add(f"argoverse2/train/copy-{n:05d}", encode(copy, DEFAULT_CODEC))
        writer.finish({"format": "smartpretrain.shards", "schema_version": SCHEMA_VERSION, "codec": DEFAULT_CODEC,
                       "dataset": "argoverse2", "split": "train"})
    (shard_set,) = ShardSet.resolve(ours)
    blobs = [raw.blob for raw in shard_set.iter_raw()]
    return ours, blobs


def write_litdata(out: Path, blobs: list[bytes], chunk_bytes: int) -> bool:
    try:
        from litdata.streaming.writer import BinaryWriter
    except ImportError:
        return False
    if not (out / "index.json").exists():
        writer = BinaryWriter(str(out), chunk_bytes=chunk_bytes)
        for i, blob in enumerate(blobs):
            writer.add_item(i, {"blob": blob})
        writer.done()
        writer.merge()
    return True


def import_mosaic():
    """mosaicml-streaming, or None. Its package imports its vision datasets, hence torchvision, at import; the PyPI
    torchvision wheel does not load beside a CPU torch (`operator torchvision::nms does not exist`), and nothing
    here uses those datasets: without a working torchvision, two empty stand-in modules let the core import."""
    import importlib.machinery
    import types

    try:
        import torchvision  # noqa: F401
    except Exception:
        for name in ("torchvision", "torchvision.datasets", "torchvision.transforms",
                     "torchvision.transforms.functional"):
            module = sys.modules[name] = types.ModuleType(name)
            module.__spec__ = importlib.machinery.ModuleSpec(name, None)
        sys.modules["torchvision.datasets"].VisionDataset = object
        sys.modules["torchvision.transforms.functional"].to_tensor = None
    try:
        import streaming
    except ImportError:
        return None
    return streaming


def write_mds(out: Path, blobs: list[bytes], size_limit: int) -> bool:
    streaming = import_mosaic()
    if streaming is None:
        return False
    MDSWriter = streaming.MDSWriter
    if not (out / "index.json").exists():
        with MDSWriter(out=str(out), columns={"blob": "bytes"}, size_limit=size_limit) as writer:
            for blob in blobs:
                writer.write({"blob": blob})
    return True


# -- loaders: each returns an iterable of decoded Scenarios for one epoch (`epoch` given for shuffling peers) ------
class _Decoded(IterableDataset):
    def __init__(self, items: Iterable, blob: Callable) -> None:
        self.items, self.blob = items, blob

    def __iter__(self):
        for item in self.items:
            yield decode(self.blob(item))


def _loader(dataset, workers: int) -> DataLoader:
    return DataLoader(dataset, batch_size=BATCH, num_workers=workers, collate_fn=list)


def make_loaders(paths: dict[str, str], remote: bool, cache: Path, workers: int) -> dict[str, Callable]:
    """name -> (lambda epoch: iterable of batches). Each call makes the loader of one run (a fresh cache)."""
    loaders: dict[str, Callable] = {}
    ours = paths["ours"]

    def shard_stream():
        stream = ShardStream([ours], batch_size=BATCH, shuffle_buffer=64,
                             cache_dir=cache / "ours" if remote else None)

        def epoch(e: int):
            stream.set_epoch(e)
            return _loader(stream, workers)
        return epoch

    def scenario_dataset():
        dataset = ScenarioDataset(ours, cache_dir=cache / "ours-sd" if remote else None)

        def epoch(e: int):
            dataset.set_epoch(e)
            return _loader(dataset, workers)
        return epoch

    loaders["ShardStream"] = shard_stream
    loaders["ScenarioDataset"] = scenario_dataset
    try:
        import litdata

        def lit():
            source = litdata.streaming.resolver.Dir(path=str(cache / "litdata"), url=paths["litdata"]) if remote \
                else paths["litdata"]

            class Decoded(litdata.StreamingDataset):
                def __getitem__(self, index):
                    return decode(super().__getitem__(index)["blob"])

            dataset = Decoded(source, shuffle=True, seed=0)

            def epoch(e: int):
                dataset.set_epoch(e + 1)
                return _loader(dataset, workers)
            return epoch
        loaders["LitData"] = lit
    except ImportError:
        print("skipped LitData: litdata is not installed")
    streaming = import_mosaic()
    if not remote and streaming is not None:
        def mds():
            streaming.base.util.clean_stale_shared_memory()

            class Decoded(streaming.StreamingDataset):
                def get_item(self, sample_id: int, retry: int = 7):
                    return decode(super().get_item(sample_id, retry)["blob"])

            dataset = Decoded(local=paths["mds"], batch_size=BATCH, shuffle=True, shuffle_seed=0)

            def epoch(e: int):
                return _loader(dataset, workers)
            return epoch
        loaders["mosaic MDS"] = mds
    elif streaming is None:
        print("skipped mosaicml-streaming: it is not installed")
    try:
        import webdataset as wds

        def web():
            urls = paths["wds"]
            kwargs = {"cache_dir": str(cache / "wds")} if remote else {}
            if remote:
                (cache / "wds").mkdir(parents=True, exist_ok=True)

            def epoch(e: int):
                dataset = wds.WebDataset(urls, shardshuffle=len(urls), seed=e, empty_check=False,
                                         nodesplitter=wds.single_node_only, workersplitter=wds.split_by_worker,
                                         **kwargs).shuffle(64).map(lambda s: decode(s["scenario.msgpack"]))
                return _loader(dataset, workers)
            return epoch
        loaders["webdataset"] = web
    except ImportError:
        print("skipped webdataset: it is not installed")
    return loaders


# -- checks and timing --------------------------------------------------------------------------------------------
def same_scenario(a: Scenario, b: Scenario) -> str | None:
    for name in ARRAY_FIELDS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            return name
    if a.meta() != b.meta() or list(a.track_id) != list(b.track_id):
        return "meta"
    return None


def check(name: str, batches: Iterable, reference: dict[str, Scenario]) -> None:
    got = [s for batch in batches for s in batch]
    ids = [s.scenario_id for s in got]
    if sorted(ids) != sorted(reference):
        raise SystemExit(f"{name}: {len(ids)} scenarios ({len(set(ids))} distinct), expected {len(reference)}")
    for scenario in got:
        wrong = same_scenario(scenario, reference[scenario.scenario_id])
        if wrong:
            raise SystemExit(f"{name}: {scenario.scenario_id}: field {wrong} differs from decode()")


def timed_epoch(batches: Iterable) -> tuple[float, int]:
    start = time.perf_counter()
    n = sum(len(batch) for batch in batches)
    return time.perf_counter() - start, n


# -- HTTP ---------------------------------------------------------------------------------------------------------
SERVER = """
import sys, threading
from pathlib import Path
from smartpretrain.schema.serve import ShardRequestHandler, make_server
root, log = Path(sys.argv[1]), open(sys.argv[2], "a", buffering=1)
class Counting(ShardRequestHandler):
    def _serve(self, send_body):
        super()._serve(send_body)
        log.write(f"{self.path} {self.headers.get('Range') or '-'}\\n")
server = make_server(root)
server.RequestHandlerClass = type("H", (Counting,), {"root": root, "quiet": True})
print(server.server_address[1], flush=True)
server.serve_forever()
"""


def start_server(root: Path, log: Path) -> tuple[subprocess.Popen, str]:
    process = subprocess.Popen([sys.executable, "-c", SERVER, str(root), str(log)], stdout=subprocess.PIPE, text=True)
    port = int(process.stdout.readline())
    return process, f"http://127.0.0.1:{port}/"


def register_litdata_http() -> None:
    """LitData has no http(s) downloader: this one GETs a chunk to a temp name and renames it (its contract)."""
    try:
        from litdata.streaming import downloader
    except ImportError:
        return

    class HttpDownloader(downloader.Downloader):
        def download_file(self, remote_filepath: str, local_filepath: str) -> None:
            if os.path.exists(local_filepath):
                return
            os.makedirs(os.path.dirname(local_filepath), exist_ok=True)
            tmp = f"{local_filepath}.tmp.{os.getpid()}.{threading.get_ident()}"
            with urllib.request.urlopen(remote_filepath) as response, open(tmp, "wb") as f:
                shutil.copyfileobj(response, f, 1 << 20)
            os.replace(tmp, local_filepath)

    for prefix in ("http://", "https://"):
        downloader.register_downloader(prefix, HttpDownloader, overwrite=True)


def main() -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--distinct", type=int, default=200)
    parser.add_argument("--scenarios", type=int, default=2000)
    parser.add_argument("--shard-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--modes", nargs="+", default=["local", "http"])
    parser.add_argument("--work", type=Path, default=None, help="keep the generated data here (reused)")
    parser.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "stream_peers.json")
    parser.add_argument("--md", type=Path, default=REPO / "bench" / "results" / "stream_peers.md")
    parser.add_argument("--from-json", type=Path, default=None, help="only write the report of an earlier run's JSON")
    args = parser.parse_args()
    if args.from_json is not None:
        return rerender(args.from_json, args)
    work = args.work or Path(tempfile.mkdtemp(prefix="stream-peers-"))
    info = machine()
    ours, blobs = make_data(work, args.distinct, args.scenarios, args.shard_size)
    shard_bytes = int(np.median([p.stat().st_size for p in ours.glob("shard-*.tar")]))
    write_litdata(work / "www" / "litdata", blobs, shard_bytes)
    write_mds(work / "www" / "mds", blobs, shard_bytes)
    sizes = {name: sum(p.stat().st_size for p in (work / "www" / name).rglob("*") if p.is_file())
             for name in ("ours", "litdata", "mds") if (work / "www" / name).is_dir()}
    print(f"{len(blobs)} scenarios ({args.distinct} distinct), bytes on disk: {sizes}; load {loadavg()}")
    reference = {s.scenario_id: s for s in (decode(b) for b in blobs)}
    register_litdata_http()
    log = work / "requests.log"
    server, url = start_server(work / "www", log)
    tars = sorted(p.name for p in ours.glob("shard-*.tar"))
    paths = {"local": {"ours": str(ours), "litdata": str(work / "www" / "litdata"), "mds": str(work / "www" / "mds"),
                       "wds": [str(ours / t) for t in tars]},
             "http": {"ours": url + "ours/", "litdata": url + "litdata", "wds": [url + "ours/" + t for t in tars]}}
    results: dict[str, dict] = {}
    try:
        modes = [(mode, w) for mode in args.modes for w in args.workers]
        for mode, workers in modes:  # correctness first, once per loader and mode
            for name, make in make_loaders(paths[mode], mode == "http", work / "cache-check", workers).items():
                check(f"{name} ({mode}, {workers} workers)", make()(0), reference)
            shutil.rmtree(work / "cache-check", ignore_errors=True)
        print(f"every loader's epoch equals decode() field by field; load {loadavg()}")
        for repeat in range(args.repeats):
            order = [(mode, w, name) for mode, w in modes
                     for name in make_loaders(paths[mode], mode == "http", work / "c", w)]
            random.Random(repeat).shuffle(order)
            for mode, workers, name in order:
                cache = work / f"cache-{repeat}"
                shutil.rmtree(cache, ignore_errors=True)
                make = make_loaders(paths[mode], mode == "http", cache, workers)[name]
                run = make()
                before = log.stat().st_size if log.exists() else 0
                for epoch in range(args.epochs):
                    seconds, n = timed_epoch(run(epoch))
                    key = f"{mode}|{workers}|{'cold' if epoch == 0 else 'warm'}"
                    results.setdefault(key, {}).setdefault(name, []).append(n / seconds)
                if mode == "http":
                    shard_gets = sum(1 for line in log.read_text()[before:].splitlines()
                                     if ".tar" in line or "chunk" in line or ".bin" in line)
                    results.setdefault(f"{mode}|{workers}|shard GETs", {}).setdefault(name, []).append(shard_gets)
                shutil.rmtree(cache, ignore_errors=True)
            print(f"repeat {repeat + 1}/{args.repeats} done; load {loadavg()}", flush=True)
            args.repeats_done = repeat + 1
            report(results, info, sizes, args, quiet=True)  # after every repeat: a cut-short run keeps its figures
    finally:
        server.kill()
    report(results, info, sizes, args)


OURS = ("ShardStream", "ScenarioDataset")


def report(results: dict, info: dict, sizes: dict, args, end_load: list[float] | None = None,
           command: str | None = None, quiet: bool = False) -> None:
    """The Markdown table (ours and each peer in scenarios/s, and ours over the fastest peer: the target is >= 1.0)
    and the JSON of every repeat."""
    end_load = end_load or loadavg()
    table = {key: {"median": {n: statistics.median(v) for n, v in by.items()}, "all": by}
             for key, by in results.items()}
    peers = sorted({n for key, t in table.items() for n in t["median"] if n not in OURS})
    command = command or " ".join([".venv/bin/python", "bench/stream_peers.py", *sys.argv[1:]])
    lines = [f"# ShardStream and ScenarioDataset vs peer loaders ({info['date']}, load average "
             f"{info['loadavg_at_start']} at start, {end_load} at end)", "",
             f"`{command}`: {args.scenarios} AV2 "
             f"scenarios ({args.distinct} distinct scenes, `--tracks all`), {BATCH} a batch, {args.epochs} epochs a "
             f"run, median over {getattr(args, 'repeats_done', args.repeats)} interleaved repeats (of "
             f"{args.repeats} asked), every loader's epoch checked against `decode()` "
             f"field by field first; bytes on disk {sizes}. Scenarios/s; the last two columns are ours over the "
             f"fastest peer in that row (target >= 1.0).", "",
             "| mode | workers | epoch | " + " | ".join(OURS + tuple(peers)) + " | ShardStream / best peer | "
             "ScenarioDataset / best peer |", "|---" * (5 + len(OURS) + len(peers)) + "|"]
    for key in sorted(k for k in table if not k.endswith("shard GETs")):
        mode, workers, epoch = key.split("|")
        median = table[key]["median"]
        cells = [f"{median[n]:.0f}" if n in median else "-" for n in OURS + tuple(peers)]
        best = max((median[n] for n in peers if n in median), default=float("nan"))
        ratios = [f"**{median[n] / best:.2f}**" if n in median else "-" for n in OURS]
        lines.append(f"| {mode} | {workers} | {epoch} | " + " | ".join(cells + ratios) + " |")
    gets = {k: t for k, t in table.items() if k.endswith("shard GETs")}
    if gets:
        lines += ["", f"Shard (chunk) requests to the server per run of {args.epochs} epochs (median; "
                  f"{len(list((Path(args.work or '.') / 'www' / 'ours').glob('shard-*.tar'))) or '?'} shards):", ""]
        lines += [f"- {k.split('|')[0]}, {k.split('|')[1]} workers: " +
                  ", ".join(f"{n} {v:.0f}" for n, v in sorted(t["median"].items())) for k, t in sorted(gets.items())]
    args.md.write_text("\n".join(lines) + "\n")
    args.json.write_text(json.dumps({"machine": info, "loadavg_at_end": end_load, "command": command, "args": {
        k: str(v) for k, v in vars(args).items()}, "bytes_on_disk": sizes, "results": results}, indent=1))
    if not quiet:
        print("\n".join(lines))


def rerender(path: Path, args) -> None:
    """The report again from a JSON this script wrote (`--from-json`)."""
    stored = json.loads(path.read_text())
    for name in ("distinct", "scenarios", "repeats", "epochs"):
        setattr(args, name, int(stored["args"][name]))
    args.repeats_done = int(stored["args"].get("repeats_done", args.repeats))
    results = {k: v["all"] if "all" in v else v for k, v in stored["results"].items()}  # older files kept both
    report(results, stored["machine"], stored["bytes_on_disk"], args, stored["loadavg_at_end"],
           stored.get("command") or ".venv/bin/python bench/stream_peers.py")


if __name__ == "__main__":
    main()
