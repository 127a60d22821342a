"""Every scenario under a path or URL: the one-call way to read shard sets (shardset.ShardSet has the rest)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from smartpretrain.schema.shardset import Sample, ShardSet


def iter_scenarios(spec: str | Path, verify: bool = True) -> Iterator[Sample]:
    """Every scenario under a manifest, shard-set folder, folder above shard sets or URL, set by set in stored
    order; each manifest is read only when its turn comes. With `verify` every shard's size, sha256 and count are
    checked against its manifest (ShardError names what does not match)."""
    for location in ShardSet.locate(spec):  # raises ManifestError when there is none
        yield from ShardSet.open(location).iter_samples(verify)
