"""The skips of a run, reported rather than hidden: counted by reason, corrupt samples named (the first
MAX_NAMED_SKIPS of them in summary.json), each corrupt sample warned about once as its batch arrives, and carried
through checkpoints so that the totals of a resumed run are those of the whole run."""

from __future__ import annotations

import sys
from collections import Counter
from typing import Any

from smartpretrain.train.runtime.batches import StepBatch
from smartpretrain.train.runtime.launch import Launch, gather_objects
from tqdm import tqdm

MAX_NAMED_SKIPS = 1000  # corrupt samples named in summary.json (all are counted)


class SkipRecords:
    """This rank's skip records (rank 0 also holds those restored from a checkpoint, so sums over ranks are
    global), and the warning line for each corrupt sample as it is seen."""

    def __init__(self, layout: Launch, bar: tqdm) -> None:
        self.layout, self.bar = layout, bar
        self.counts: Counter = Counter()
        self.corrupt: list[tuple[str, str | None, str]] = []
        self.corrupt_total = 0
        self._warned_shards: set[str] = set()

    def restore(self, state: dict[str, Any]) -> None:
        self.counts.update({str(k): int(v) for k, v in state.get("skipped", {}).items()})
        self.corrupt = [(str(s), None if k is None else str(k), str(r)) for s, k, r in state.get("skipped_samples", [])]
        self.corrupt_total = int(state.get("skipped_corrupt", len(self.corrupt)))

    def add(self, item: StepBatch) -> None:
        self.counts.update(item.skipped)
        for shard, key, reason in item.corrupt:
            self.corrupt_total += 1
            if len(self.corrupt) < MAX_NAMED_SKIPS:
                self.corrupt.append((shard, key, reason))
            if key is None and shard in self._warned_shards:
                continue
            self._warned_shards.add(shard)
            where = f"rank {self.layout.rank}: " if self.layout.distributed else ""
            what = f"{shard}: sample {key}" if key is not None else f"every sample of {shard} this rank reads"
            self.bar.write(f"warning: {where}--skip-corrupt skipped {what}: {reason}", file=sys.stderr)

    def merged(self) -> dict[str, Any]:
        """Every rank's records together (a collective: all ranks call it at the same point)."""
        parts = gather_objects((dict(self.counts), self.corrupt, self.corrupt_total), self.layout)
        counts: Counter = Counter()
        corrupt: list[tuple[str, str | None, str]] = []
        for part_counts, part_corrupt, _ in parts:
            counts.update(part_counts)
            corrupt.extend(part_corrupt)
        return {"skipped": dict(counts), "skipped_corrupt": sum(p[2] for p in parts),
                "skipped_samples": [list(c) for c in corrupt[:MAX_NAMED_SKIPS]]}
