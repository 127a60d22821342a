"""What a resume must find unchanged, checked before it trains a step: the shard sets' contents and the options.

A checkpoint stores each rank's position in the stream as a count of scenarios of an epoch order that the shard
sets define. Shards re-converted in place (another shard size, fewer scenarios) give another order of another
length, so the same count points elsewhere and the schedule's length changes: the resumed run would silently be
another run. So every checkpoint records each set's content digest (`shard_set_records`: sha256 over its
dataset, split and the manifest's shard list — path, count and sha256 of every shard —, which a converter writes
only from the shards' bytes), and a resume refuses a set whose digest, scenario or shard count changed, naming
the set and both values. A set found elsewhere with the same digest (the shards moved or were mirrored) is fine.

Options: a resumed run keeps the options it was started with. An option given again must have the run's value,
except those declared `resumable` (runtime/options.py: workers, logging and checkpoint intervals, what to do on a
bad step, the device, where the shards are), which change nothing a step computes; anything else is refused with
the flag and both values.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from typing import Any

from smartpretrain.train.runtime.options import Option, OptionError

DIGEST_SHOWN = 12  # hex digits of a digest a message shows


def set_digest(manifest: Mapping[str, Any]) -> str:
    """sha256 of what a shard set holds: its dataset, split and every shard's path, count and sha256."""
    shards = [[str(e.get("path")), int(e.get("count", 0)), str(e.get("sha256", ""))] for e in manifest["shards"]]
    text = json.dumps({"dataset": manifest.get("dataset"), "split": manifest.get("split"), "shards": shards},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def shard_set_records(stream: Any) -> list[dict[str, Any]]:
    """One record per shard set of a ShardStream, in stream order: what a checkpoint stores."""
    return [{"manifest": shard_set.source, "dataset": str(shard_set.manifest.get("dataset")),
             "split": str(shard_set.manifest.get("split")), "shards": len(shard_set.entries),
             "scenarios": int(sum(shard_set.counts)), "digest": set_digest(shard_set.manifest)}
            for shard_set in stream.sets]


def _described(record: Mapping[str, Any]) -> str:
    return (f"{record['scenarios']} scenarios in {record['shards']} shards (digest "
            f"{str(record['digest'])[:DIGEST_SHOWN]})")


def shard_set_changes(saved: list[dict[str, Any]] | None, now: list[dict[str, Any]]) -> list[str]:
    """What differs between the sets a checkpoint recorded and the run's sets now, one phrase per set (empty:
    the same data; `saved` None: a checkpoint older than these records, nothing to compare)."""
    if saved is None:
        return []
    if len(saved) != len(now):
        return [f"the checkpoint recorded {len(saved)} shard set(s) ({', '.join(s['manifest'] for s in saved)}), "
                f"the run now has {len(now)} ({', '.join(s['manifest'] for s in now)})"]
    changes = []
    for before, after in zip(saved, now, strict=True):
        if before["digest"] == after["digest"]:
            continue
        moved = "" if before["manifest"] == after["manifest"] else f" (recorded at {before['manifest']})"
        changes.append(f"shard set {after['manifest']}{moved} ({after['dataset']}/{after['split']}): "
                       f"{_described(before)} at the checkpoint, {_described(after)} now")
    return changes


def _plain(value: Any) -> Any:
    """A value as config.json holds it (tuples as lists), so that a stored and a given value compare."""
    return json.loads(json.dumps(value))


def option_changes(stored: Mapping[str, Any], now: Mapping[str, Any], options: Iterable[Option]) -> list[str]:
    """Options whose value `now` differs from the run's `stored` config.json, except the resumable ones: one
    phrase each, naming the flag and both values. Keys only one side has (an option of another version) pass, and
    so does None now (unset: decided when the run started, e.g. `warmup_steps`, which config.json holds derived)."""
    changes = []
    for option in options:
        if option.resumable or option.name not in stored or now.get(option.name) is None:
            continue
        before, after = _plain(stored[option.name]), _plain(now[option.name])
        if before != after:
            changes.append(f"{option.first_flag} {after!r} (the run has {before!r})")
    return changes


def check_resumed_options(stored: Mapping[str, Any], now: Mapping[str, Any], options: Iterable[Option],
                          run: str) -> None:
    """Refuse a resume of `run` with options that differ from those it was started with (module doc)."""
    changes = option_changes(stored, now, options)
    if changes:
        raise OptionError(f"--resume {run}: {'; '.join(changes)}: a resumed run keeps the options it was started "
                          f"with (leave them out to continue it, or start a new run with another --out)")
