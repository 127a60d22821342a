"""Scenarios -> webdataset tar shards + per-shard records + manifest, atomic, resumable, deterministic.

The unit of work is one output shard: a fixed slice of the sorted input list. A shard is written under a temp name
and renamed when whole, then its record (count, sha256, member index, skips, retention) is written the same way;
a shard counts as done only when both exist and agree, so a crash or kill never leaves a file that looks complete.
The same input and config always give the same bytes (sorted input, fixed tar headers, no timestamps).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import sys
import traceback
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from ..schema import AgentType, ValidationError, encode, validate
from ..schema.manifest import MANIFEST_FORMAT, MANIFEST_NAME, SKIPPED_NAME, member_name
from ..schema.setio import atomic_write, member_digests, record_entry, record_name, shard_name, tar_bytes, write_record
from ..schema.setio import sample_key as shard_key
from .config import ConvertConfig
from .datasets import get_format
from .errors import OutputConflict, SkipScenario
from .tracks import TrackStats


@dataclass(frozen=True)
class ShardTask:
    index: int
    items: tuple[str, ...]
    out_dir: str
    split: str
    config: ConvertConfig


def plan_shards(items: list[str | Path], shard_size: int) -> list[tuple[int, tuple[str, ...]]]:
    """Fixed slices of the sorted inputs (formats make item strings sort in source order, e.g. zero-padded)."""
    ordered = sorted(str(p) for p in items)
    return [(i // shard_size, tuple(ordered[i:i + shard_size])) for i in range(0, len(ordered), shard_size)]


def inputs_digest(items: tuple[str, ...]) -> str:
    """Identity of a shard's inputs by name (not absolute path), so a moved source still resumes."""
    return hashlib.sha256("\n".join(Path(i).name for i in items).encode()).hexdigest()[:16]


def convert_shard(task: ShardTask) -> dict:
    """Convert one slice of inputs into one shard; every input ends up written or in `skipped`."""
    fmt = get_format(task.config.dataset)
    members: list[tuple[str, bytes]] = []
    skipped: list[dict] = []
    stats = TrackStats()
    agent_types: Counter = Counter()
    keys: set[str] = set()
    for item in task.items:
        try:
            scenario, scenario_stats = fmt.read(item, task.split, task.config)
            validate(scenario)
            key = shard_key(scenario.dataset, task.split, scenario.scenario_id)
            if key in keys:
                raise SkipScenario("duplicate scenario id", f"{item}: {scenario.scenario_id} already in this shard")
            keys.add(key)
            members.append((member_name(key), encode(scenario, task.config.codec)))
        except SkipScenario as exc:
            skipped.append({"file": item, "reason": exc.reason, "detail": exc.detail})
            continue
        except ValidationError as exc:
            skipped.append({"file": item, "reason": "failed validation", "detail": str(exc)})
            continue
        except Exception as exc:  # a converter bug must not lose the rest of the run; the report keeps it
            where = traceback.extract_tb(exc.__traceback__)[-1]
            skipped.append({"file": item, "reason": "converter error",
                            "detail": f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})"})
            continue
        stats.add(scenario_stats)
        agent_types.update(AgentType(t).name.lower() for t in scenario.agent_type.tolist())
    out_dir = Path(task.out_dir)
    data, index = tar_bytes(members)
    atomic_write(out_dir / shard_name(task.index), data)
    record = {
        "shard": shard_name(task.index),
        "index": task.index,
        "config_hash": task.config.digest(),
        "inputs_hash": inputs_digest(task.items),
        "found": len(task.items),
        "count": len(members),
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "skipped": skipped,
        "tracks": stats.as_dict(),
        "agents_by_type": dict(sorted(agent_types.items())),
        "members": index,
        "member_sha256": member_digests(members),
    }
    return write_record(out_dir / record_name(task.index), record)


def load_done_record(out_dir: Path, index: int, config: ConvertConfig, items: tuple[str, ...]) -> dict | None:
    """The record of a finished shard, or None when the shard must be (re)written."""
    record_path, shard_path = out_dir / record_name(index), out_dir / shard_name(index)
    if not record_path.is_file() or not shard_path.is_file():
        return None
    try:
        record_bytes = record_path.read_bytes()
        record = json.loads(record_bytes)
    except (OSError, ValueError):
        return None
    record["record_sha256"] = hashlib.sha256(record_bytes).hexdigest()
    if record.get("config_hash") != config.digest():
        raise OutputConflict(
            f"{out_dir} holds shards made with another converter config (hash {record.get('config_hash')}, "
            f"now {config.digest()}): use another --out or delete that folder")
    if record.get("inputs_hash") != inputs_digest(items):
        raise OutputConflict(
            f"{shard_path} was made from other source scenarios than shard {index} of this run (the source "
            f"changed, or another dataset was converted here): use another --out or delete {out_dir}")
    if shard_path.stat().st_size != record.get("bytes"):
        return None
    return record


def build_manifest(dataset: str, split: str, config: ConvertConfig, records: list[dict], planned: int) -> dict:
    """Totals and per-shard entries; deterministic (no timestamps, shards in index order)."""
    stats = TrackStats()
    agent_types: Counter = Counter()
    reasons: Counter = Counter()
    for r in records:
        stats.add(TrackStats.from_dict(r["tracks"]))
        agent_types.update(r["agents_by_type"])
        reasons.update(s["reason"] for s in r["skipped"])
    found = sum(r["found"] for r in records)
    written = sum(r["count"] for r in records)
    return {
        "format": MANIFEST_FORMAT,
        "schema_version": config.as_dict()["schema_version"],
        "codec": config.codec,
        "dataset": dataset,
        "split": split,
        "converter": {**config.as_dict(), "config_hash": config.digest()},
        "complete": len(records) == planned,
        "shards_planned": planned,
        "counts": {"found": found, "written": written, "skipped": found - written},
        "skip_reasons": dict(sorted(reasons.items())),
        "tracks": stats.as_dict(),
        "agents_by_type": dict(sorted(agent_types.items())),
        "shards": [record_entry(r) for r in records],
    }


@dataclass
class ConversionResult:
    out_dir: Path
    manifest: dict
    newly_written: int
    reused: int


def _worker_context(dataset: str) -> multiprocessing.context.BaseContext:
    """fork where it is safe (fastest: workers start warm); forkserver once polars is loaded in this process.

    polars' thread pool does not survive a fork of a process that has used it, and a forked child can hang (seen
    when a notebook reads with polars, then converts with workers). The forkserver imports the reader once (and
    pandas, which pyarrow's numpy conversion pulls in), so the workers it forks skip ~1 s of imports.
    """
    if "polars" not in sys.modules and "fork" in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("fork")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["pandas", "smartpretrain.convert.writer", f"smartpretrain.convert.{dataset}.read"])
    return context


def _run(tasks: list[ShardTask], workers: int) -> Iterator[dict]:
    if workers <= 1 or len(tasks) <= 1:
        yield from map(convert_shard, tasks)
        return
    prepare = get_format(tasks[0].config.dataset).prepare
    if prepare is not None:
        prepare(tasks[0].config)
    context = _worker_context(tasks[0].config.dataset)
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        yield from pool.map(convert_shard, tasks, chunksize=1)


def convert_split(items: list[str | Path], out_dir: Path, split: str, config: ConvertConfig, *, workers: int = 1,
                  part: tuple[int, int] = (0, 1), progress: bool = True) -> ConversionResult:
    """Convert one split's scenario folders into `out_dir`, skipping shards a previous run finished."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = plan_shards(items, config.shard_size)
    part_index, parts = part
    mine = [(i, chunk) for i, chunk in plan if i % parts == part_index]
    done = {i: load_done_record(out_dir, i, config, chunk) for i, chunk in mine}
    todo = [ShardTask(i, chunk, str(out_dir), split, config) for i, chunk in mine if done[i] is None]
    reused = sum(1 for r in done.values() if r is not None)
    bar = tqdm(total=sum(len(c) for _, c in mine), initial=sum(len(c) for i, c in mine if done[i] is not None),
               unit="scenario", desc=f"{config.dataset}/{split}", disable=not progress, dynamic_ncols=True)
    skipped_so_far = 0
    with bar:
        for record in _run(todo, workers):
            done[record["index"]] = record
            for s in record["skipped"]:
                bar.write(f"skipped {s['file']}: {s['reason']}" + (f" ({s['detail']})" if s["detail"] else ""))
            skipped_so_far += len(record["skipped"])
            bar.set_postfix(skipped=skipped_so_far)
            bar.update(record["found"])
    all_records = [load_done_record(out_dir, i, config, chunk) for i, chunk in plan]
    present = [r for r in all_records if r is not None]
    manifest = build_manifest(config.dataset, split, config, present, len(plan))
    if manifest["complete"]:
        skipped_lines = [json.dumps({**s, "shard": r["shard"]}) for r in present for s in r["skipped"]]
        atomic_write(out_dir / SKIPPED_NAME, "".join(line + "\n" for line in skipped_lines).encode())
        atomic_write(out_dir / MANIFEST_NAME, json.dumps(manifest, indent=2).encode())
    else:
        mine_records = [done[i] for i, _ in mine]
        part_manifest = build_manifest(config.dataset, split, config, mine_records, len(mine))
        part_manifest["complete"] = False  # this part is done, the split is not: `sp-shards merge` joins parts
        part_manifest["part"] = {"index": part_index, "count": parts, "shards_in_split": len(plan)}
        atomic_write(out_dir / f"manifest.part-{part_index}-of-{parts}.json",
                      json.dumps(part_manifest, indent=2).encode())
    return ConversionResult(out_dir, manifest, len(todo), reused)
