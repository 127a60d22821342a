"""Sources resolved to their shard sets, refusing any set (or shard) named twice: a reader promising every scenario
once per epoch must not stream one set twice because two options name it.

`--shards two --shards two/argoverse2/train`, or a local copy beside its URL, name the same set by other paths.
Paths cannot tell; the manifests can: a shard's sha256 covers its bytes, member names (dataset/split/id) included,
so two sets that list a shard of the same sha256 hold the same scenarios however they are reached. Empty shards
are left out (every empty tar has the same bytes).
"""

from __future__ import annotations

from pathlib import Path

from smartpretrain.schema.manifest import ManifestError
from smartpretrain.schema.shardset import ShardSet


class DuplicateSetError(ManifestError):
    """Two sources (or one source twice) name the same shard set, or sets sharing shards."""


def resolve_distinct(sources: list[str | Path]) -> list[list[ShardSet]]:
    """The sets of each source (`ShardSet.resolve`), in order; DuplicateSetError naming both sources when a shard
    (by sha256) is in two of them."""
    resolved = [ShardSet.resolve(source) for source in sources]
    owner: dict[str, tuple[str, ShardSet]] = {}
    for source, sets in zip(sources, resolved):
        for shard_set in sets:
            for entry in shard_set.entries:
                if int(entry["count"]) == 0:
                    continue
                earlier = owner.get(entry["sha256"])
                if earlier is not None:
                    raise DuplicateSetError(_message(earlier, (str(source), shard_set), entry))
                owner[entry["sha256"]] = (str(source), shard_set)
    return resolved


def _message(first: tuple[str, ShardSet], second: tuple[str, ShardSet], entry: dict) -> str:
    (source_a, set_a), (source_b, set_b) = first, second
    if set_a is set_b:
        return f"{set_a.source}: lists shard {entry['path']} (sha256 {entry['sha256'][:12]}...) twice"
    same = sorted(e["sha256"] for e in set_a.entries) == sorted(e["sha256"] for e in set_b.entries)
    what = "the same shard set" if same else f"shard sets sharing shard {entry['path']}"
    dataset = f"{set_b.manifest.get('dataset')}/{set_b.manifest.get('split')}"
    return (f"{source_a!r} and {source_b!r} name {what} ({dataset}: {set_a.source} and {set_b.source}, by their "
            f"shards' sha256): every scenario would be read twice; give it once")
