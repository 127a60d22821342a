"""Scenarios -> webdataset tar shards + per-shard records + manifest, atomic, resumable, deterministic.

The unit of work is one output shard: a fixed slice of the sorted input list. A shard is written under a temp name
and renamed when whole, then its record (count, sha256, member index, skips, retention, input checksums) is written
the same way. A rerun keeps a shard only when its record, its tar and its inputs agree: the tar has the recorded
size and sha256 (hashed again on every rerun, a small part of the time it took to convert), and no source file it was
made from changed since (see inputs.py: size + mtime first, crc32c of the content where those differ). Anything
else is converted again and said so, so a crash, a kill, an edited source or a damaged tar never leaves a stale
or broken shard behind a complete manifest. The same input and config always give the same bytes (sorted input,
fixed tar headers, no timestamps).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import sys
import traceback
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

from smartpretrain.convert.bounds import check_coordinates
from smartpretrain.convert.card import build_card
from smartpretrain.convert.config import ConvertConfig, config_differences
from smartpretrain.convert.datasets import get_dataset
from smartpretrain.convert.errors import OutputConflict, SkipScenario
from smartpretrain.convert.inputs import (
    InputRef,
    SharedInputs,
    changed_input,
    fingerprint,
    merge_refs,
    read_stats,
    write_stats,
)
from smartpretrain.convert.item_names import NON_UTF8_DETAIL, NON_UTF8_REASON, printable_items
from smartpretrain.convert.plugin import DatasetPlugin
from smartpretrain.convert.tracks import TrackStats
from smartpretrain.schema import AgentType, ValidationError, encode, validate
from smartpretrain.schema.manifest import MANIFEST_FORMAT, MANIFEST_NAME, SKIPPED_NAME, member_name
from smartpretrain.schema.parent_watch import exit_if_orphaned, watch_parent
from smartpretrain.schema.progress import progress_bar
from smartpretrain.schema.setio import (
    atomic_write,
    member_digests,
    record_entry,
    record_name,
    sha256_file,
    shard_name,
    tar_bytes,
    write_record,
)
from smartpretrain.schema.setio import sample_key as shard_key

CHECK_BAR_FROM_SHARDS = 16  # a progress bar for checking a previous run's shards, from this many shards on


@dataclass(frozen=True)
class ShardTask:
    index: int
    items: tuple[str, ...]
    out_dir: str
    split: str
    config: ConvertConfig
    # Content and stat entries of the inputs every shard shares (AV1: the city maps), computed once per run.
    shared_content: tuple[list, ...] = ()
    shared_stats: tuple[list, ...] = ()
    # Items named in bytes that are not UTF-8 (shown escaped): reported as skipped, never read (item_names.py).
    unreadable: frozenset[str] = frozenset()


def plan_shards(items: list[str | Path], shard_size: int) -> list[tuple[int, tuple[str, ...]]]:
    """Fixed slices of the sorted inputs (formats make item strings sort in source order, e.g. zero-padded)."""
    ordered = sorted(str(p) for p in items)
    return [(i // shard_size, tuple(ordered[i:i + shard_size])) for i in range(0, len(ordered), shard_size)]


def inputs_digest(items: tuple[str, ...]) -> str:
    """Identity of a shard's inputs by name (not absolute path), so a moved source still resumes."""
    return hashlib.sha256("\n".join(Path(i).name for i in items).encode()).hexdigest()[:16]


def shard_inputs(fmt: DatasetPlugin, items: tuple[str, ...], unreadable: frozenset[str] = frozenset()
                 ) -> list[InputRef]:
    """The source files a shard's items read, one ref per file in item order (the shared ones not included)."""
    return merge_refs(ref for item in items if item not in unreadable for ref in fmt.inputs(item))


def convert_shard(task: ShardTask) -> dict:
    """Convert one slice of inputs into one shard; every input ends up written or in `skipped`."""
    fmt = get_dataset(task.config.dataset)
    # Before reading: a later edit is caught.
    inputs, input_stats = fingerprint(shard_inputs(fmt, task.items, task.unreadable))
    members: list[tuple[str, bytes]] = []
    skipped: list[dict] = []
    stats = TrackStats()
    agent_types: Counter = Counter()
    keys: set[str] = set()
    for item in task.items:
        exit_if_orphaned()
        if item in task.unreadable:
            skipped.append({"file": item, "reason": NON_UTF8_REASON, "detail": NON_UTF8_DETAIL})
            continue
        try:
            scenario, scenario_stats = fmt.read(item, task.split, task.config)
            check_coordinates(scenario, item)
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
    exit_if_orphaned()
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
        "inputs": inputs + [list(entry) for entry in task.shared_content],
    }
    written = write_record(out_dir / record_name(task.index), record)
    write_stats(out_dir, record["shard"], input_stats + [list(entry) for entry in task.shared_stats])
    return written


def load_done_record(out_dir: Path, index: int, config: ConvertConfig, items: tuple[str, ...],
                     shared: SharedInputs | None = None, unreadable: frozenset[str] = frozenset()
                     ) -> tuple[dict | None, str | None]:
    """(the record of a finished shard, None) or (None, why it must be written again; None when it is just missing).

    Refuses (OutputConflict) a folder made with another config or from other source scenarios; a shard whose tar
    does not match its record, or whose inputs changed since, is stale and converted again.
    """
    record_path, shard_path = out_dir / record_name(index), out_dir / shard_name(index)
    if not record_path.is_file() or not shard_path.is_file():
        return None, None
    try:
        record_bytes = record_path.read_bytes()
        record = json.loads(record_bytes)
    except (OSError, ValueError):
        return None, f"its record {record_path.name} is unreadable"
    if record.get("config_hash") != config.digest():
        raise OutputConflict(config_conflict(out_dir, str(record.get("config_hash")), config))
    if record.get("inputs_hash") != inputs_digest(items):
        raise OutputConflict(
            f"{shard_path} was made from other source scenarios than shard {index} of this run (the source "
            f"changed, or another dataset was converted here): use another --out or delete {out_dir}")
    size = shard_path.stat().st_size
    if size != record.get("bytes"):
        return None, f"{shard_path.name} has {size} bytes, its record says {record.get('bytes')}"
    if sha256_file(shard_path) != record.get("sha256"):
        return None, f"{shard_path.name} does not match its record's sha256 (changed or damaged)"
    if "inputs" not in record:
        return None, "its record predates input checksums, so its inputs cannot be checked"
    cached = read_stats(out_dir, record["shard"])
    refs = shard_inputs(get_dataset(config.dataset), items, unreadable)
    changed, now = changed_input(refs, record["inputs"], cached, shared)
    if changed is not None:
        return None, f"its input {changed} changed since it was written"
    if now != cached:  # same content under a new mtime (touched, copied): remember, so the next run need not read
        write_stats(out_dir, record["shard"], now)
    record["record_sha256"] = hashlib.sha256(record_bytes).hexdigest()
    return record, None


def stored_config(out_dir: Path, config_hash: str) -> dict | None:
    """The recipe (a manifest's `converter` block) with hash `config_hash` that a folder's manifests or part
    manifests record, or None (a run killed before its first manifest leaves only the hash in its records)."""
    for path in sorted(out_dir.glob("manifest*.json")):
        try:
            converter = json.loads(path.read_text()).get("converter")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(converter, dict) and converter.get("config_hash") == config_hash:
            return converter
    return None


def config_conflict(out_dir: Path, stored_hash: str, config: ConvertConfig) -> str:
    """Why a rerun into `out_dir` is refused: the options that differ from the run that wrote it."""
    stored = stored_config(out_dir, stored_hash)
    differences = config_differences(stored, config) if stored is not None else []
    hashes = f"config hash {stored_hash} there, {config.digest()} now"
    what = "; ".join(differences) if differences else f"no manifest there says which options: {hashes}"
    return (f"{out_dir} holds shards made with other converter options: {what}"
            + (f" ({hashes})" if differences else "") + ". Rerun with the same options, use another --out, or "
            "delete that folder")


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
        "card": build_card(config),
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
    # Shards a previous run had finished that were written again, and why (e.g. "shard-000003.tar: its input
    # <id>/scenario_<id>.parquet changed since it was written").
    stale: list[str] = field(default_factory=list)
    # Every skip of the shards present (as in skipped.jsonl), for what the CLI says after the run.
    skipped: list[dict] = field(default_factory=list)


def _worker_context(plugin: DatasetPlugin) -> multiprocessing.context.BaseContext:
    """fork where it is safe (fastest: workers start warm); forkserver once polars is loaded in this process.

    polars' thread pool does not survive a fork of a process that has used it, and a forked child can hang (seen
    when a notebook reads with polars, then converts with workers). The forkserver imports the reader once (and
    pandas, which pyarrow's numpy conversion pulls in), so the workers it forks skip those imports.
    """
    if "polars" not in sys.modules and "fork" in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("fork")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["pandas", "smartpretrain.convert.writer", *plugin.preload_modules()])
    return context


def _run(tasks: list[ShardTask], workers: int) -> Iterator[dict]:
    if workers <= 1 or len(tasks) <= 1:
        yield from map(convert_shard, tasks)
        return
    plugin = get_dataset(tasks[0].config.dataset)
    if plugin.prepare is not None:
        plugin.prepare(tasks[0].config)
    context = _worker_context(plugin)
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=watch_parent,
                             initargs=(os.getpid(),)) as pool:
        yield from pool.map(convert_shard, tasks, chunksize=1)


def convert_split(items: list[str | Path], out_dir: Path, split: str, config: ConvertConfig, *, workers: int = 1,
                  part: tuple[int, int] = (0, 1), progress: bool = True) -> ConversionResult:
    """Convert one split's scenario folders into `out_dir`, skipping shards a previous run finished."""
    out_dir.mkdir(parents=True, exist_ok=True)
    texts, unreadable = printable_items(items)
    plan = plan_shards(texts, config.shard_size)
    part_index, parts = part
    mine = [(i, chunk) for i, chunk in plan if i % parts == part_index]
    shared = SharedInputs(get_dataset(config.dataset).shared_inputs(config))
    # Finished shards are hashed again (cheap per shard, not for thousands): say so when there are many.
    with progress_bar(mine, desc=f"{config.dataset}/{split}: checking finished shards", unit="shard", leave=False,
                      disable=not progress or len(mine) < CHECK_BAR_FROM_SHARDS, dynamic_ncols=True) as checking:
        checked = {i: load_done_record(out_dir, i, config, chunk, shared, unreadable) for i, chunk in checking}
    done = {i: record for i, (record, _) in checked.items()}
    stale = [f"{shard_name(i)}: {why}" for i, (_, why) in checked.items() if why is not None]
    todo = [ShardTask(i, chunk, str(out_dir), split, config, unreadable=unreadable & frozenset(chunk))
            for i, chunk in mine if done[i] is None]
    if todo and shared.refs:  # read once here, not once per shard in the workers
        todo = [replace(task, shared_content=tuple(shared.content), shared_stats=tuple(shared.stats))
                for task in todo]
    reused = sum(1 for r in done.values() if r is not None)
    bar = progress_bar(total=sum(len(c) for _, c in mine),
                       initial=sum(len(c) for i, c in mine if done[i] is not None), unit="scenario",
                       desc=f"{config.dataset}/{split}", disable=not progress, dynamic_ncols=True)
    skipped_so_far = 0
    with bar:
        for line in stale:
            bar.write(f"stale {line}: converting it again")
        for record in _run(todo, workers):
            done[record["index"]] = record
            for s in record["skipped"]:
                bar.write(f"skipped {s['file']}: {s['reason']}" + (f" ({s['detail']})" if s["detail"] else ""))
            skipped_so_far += len(record["skipped"])
            bar.set_postfix(skipped=skipped_so_far, refresh=False)  # drawn by the update below
            bar.update(record["found"])
    # This run's shards are checked or new; the other parts' are checked once here.
    all_records = [done[i] if i in done else load_done_record(out_dir, i, config, chunk, shared, unreadable)[0]
                   for i, chunk in plan]
    present = [r for r in all_records if r is not None]
    manifest = build_manifest(config.dataset, split, config, present, len(plan))
    skipped = [{**s, "shard": r["shard"]} for r in present for s in r["skipped"]]
    if manifest["complete"]:
        atomic_write(out_dir / SKIPPED_NAME, "".join(json.dumps(s) + "\n" for s in skipped).encode())
        atomic_write(out_dir / MANIFEST_NAME, json.dumps(manifest, indent=2).encode())
    else:
        mine_records = [done[i] for i, _ in mine]
        part_manifest = build_manifest(config.dataset, split, config, mine_records, len(mine))
        part_manifest["complete"] = False  # this part is done, the split is not: `sp-shards merge` joins parts
        part_manifest["part"] = {"index": part_index, "count": parts, "shards_in_split": len(plan)}
        atomic_write(out_dir / f"manifest.part-{part_index}-of-{parts}.json",
                      json.dumps(part_manifest, indent=2).encode())
    return ConversionResult(out_dir, manifest, len(todo), reused, stale, skipped)
