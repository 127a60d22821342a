"""Which source dataset each training item comes from, as small integer codes into one table per run.

The table (`run_sources`) is the datasets of the run's shard sets, read from their manifests, each once, in the
order the sets were given: the same on every rank whatever a rank's batches hold, so per-source figures
(runtime/per_source.py) have the same names everywhere and every rank takes part in the same collectives.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch


def run_sources(stream: Any) -> tuple[str, ...]:
    """The code → name table of a run: the datasets of `stream`'s shard sets (a ShardStream's `sets`)."""
    names: list[str] = []
    for shard_set in stream.sets:
        name = str(shard_set.manifest["dataset"])
        if name not in names:
            names.append(name)
    return tuple(names)


def source_codes(datasets: Sequence[str], sources: Sequence[str]) -> torch.Tensor:
    """int64 codes of `datasets` in the table `sources`; a dataset missing from it is an error that names it."""
    index = {name: code for code, name in enumerate(sources)}
    missing = sorted(set(datasets) - set(index))
    if missing:
        raise ValueError(f"dataset(s) {', '.join(missing)} of a batch are not among the run's sources "
                         f"{', '.join(sources) or '(none)'}")
    return torch.tensor([index[d] for d in datasets], dtype=torch.int64)
