"""`sp-shards check-leakage`: scenario ids (and, optionally, identical contents) found in more than one set.

A scenario in both a pre-training set and an evaluation split inflates every number measured on it. Ids come from
each sample's metadata (the true id, not the sanitized tar key); `--content` also fingerprints the agent tracks in
the source frame, which catches a scenario re-published under another id.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from pathlib import Path

import numpy as np
from smartpretrain.schema.codec import decode, sample_meta
from smartpretrain.schema.shardset import ShardSet


def content_fingerprint(blob: bytes) -> str:
    """sha256 of the valid agent positions in the source frame, rounded to centimetres (ids and origins aside)."""
    sc = decode(blob)
    world = np.round(sc.world_position()[..., :2] * 100).astype(np.int64)
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(sc.valid[:, : sc.num_native_steps]).tobytes())
    digest.update(np.ascontiguousarray(world[:, : sc.num_native_steps]).tobytes())
    return digest.hexdigest()


def check(paths: list[str | Path], content: bool = False) -> dict:
    """The leakage report: every id (or content) that occurs in more than one set, or twice within one set."""
    where: dict[str, list[str]] = defaultdict(list)
    contents: dict[str, list[tuple[str, str]]] = defaultdict(list)
    sets = []
    for location in ShardSet.locate_all(paths):
        shard_set = ShardSet.open(location)
        name = shard_set.name
        count = 0
        for raw in shard_set.iter_raw():
            sid = str(sample_meta(raw.blob)["scenario_id"])
            where[sid].append(name)
            if content:
                contents[content_fingerprint(raw.blob)].append((name, sid))
            count += 1
        sets.append({"set": name, "manifest": location, "scenarios": count})
    leaked = {sid: sorted(set(names)) for sid, names in sorted(where.items()) if len(set(names)) > 1}
    duplicated = {sid: sorted(names) for sid, names in sorted(where.items())
                  if len(names) > len(set(names))}
    same_content = [sorted({f"{s}:{i}" for s, i in hits}) for hits in contents.values()
                    if len({i for _, i in hits}) > 1]
    pairs: dict[str, int] = defaultdict(int)
    for names in leaked.values():
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                pairs[f"{a} & {b}"] += 1
    return {
        "format": "smartpretrain.leakage",
        "sets": sets,
        "leaked_ids": leaked,
        "leaks_by_pair": dict(sorted(pairs.items())),
        "duplicates_within_a_set": duplicated,
        "same_content_other_id": sorted(same_content) if content else None,
        "leakage": bool(leaked or duplicated or (content and same_content)),
    }


def summary(rep: dict) -> str:
    """A few human lines; the JSON report has the full lists."""
    lines = [f"{len(rep['sets'])} set(s), {sum(s['scenarios'] for s in rep['sets'])} scenarios checked"]
    lines += [f"  {pair}: {n} shared scenario id(s)" for pair, n in rep["leaks_by_pair"].items()]
    if rep["duplicates_within_a_set"]:
        lines.append(f"  {len(rep['duplicates_within_a_set'])} id(s) occur twice within one set")
    if rep["same_content_other_id"]:
        lines.append(f"  {len(rep['same_content_other_id'])} group(s) of identical tracks under different ids/sets")
    lines.append("LEAKAGE FOUND" if rep["leakage"] else "no leakage")
    return "\n".join(lines)
