"""The incomplete-track policy and the retention figures that make its cost visible."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass
class TrackStats:
    """Per-scenario (and, summed, per-run) retention: what `--tracks complete` kept of the source."""

    total: int = 0
    kept: int = 0
    complete: int = 0
    valid_steps: Counter = field(default_factory=Counter)  # valid-step count -> tracks, before filtering

    def add(self, other: TrackStats) -> None:
        self.total += other.total
        self.kept += other.kept
        self.complete += other.complete
        self.valid_steps.update(other.valid_steps)

    def as_dict(self) -> dict:
        return {
            "tracks_total": self.total,
            "tracks_kept": self.kept,
            "tracks_complete": self.complete,
            "retention": round(self.kept / self.total, 4) if self.total else None,
            "valid_steps_histogram": {str(k): v for k, v in sorted(self.valid_steps.items())},
        }

    @classmethod
    def from_dict(cls, d: dict) -> TrackStats:
        return cls(d["tracks_total"], d["tracks_kept"], d["tracks_complete"],
                   Counter({int(k): v for k, v in d["valid_steps_histogram"].items()}))


def select_tracks(valid: np.ndarray, always_keep: np.ndarray, policy: str) -> tuple[np.ndarray, TrackStats]:
    """Rows to keep under `policy` ('complete': valid on every native step; 'all') over native-step masks [A,N]."""
    counts = valid.sum(axis=1)
    complete = counts == valid.shape[1]
    keep = complete | always_keep if policy == "complete" else np.ones(len(valid), dtype=bool)
    stats = TrackStats(total=len(valid), kept=int(keep.sum()), complete=int(complete.sum()),
                       valid_steps=Counter(counts.tolist()))
    return keep, stats
