"""What the loader hands the trainer: one `StepBatch` per chunk of the rank's sample order, with the stream's
bookkeeping (scenarios consumed, skips by reason, corrupt samples named) beside the collated batch, and a data
error raised in a worker carried as it is (loop.py's docstring: why one item per scenario)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from smartpretrain.schema.codec import DecodeError
from smartpretrain.schema.manifest import ManifestError
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.schema.storage import RemoteError
from smartpretrain.schema.versioning import SchemaVersionError
from smartpretrain.train.data.pairs import SkippedScenario
from smartpretrain.train.data.stream import SkippedSample
from torch.utils.data import IterableDataset

# Errors of the data (not of the code) that a DataLoader worker hands to the trainer as they are (see CarryErrors)
DATA_ERRORS = (ShardError, ManifestError, SchemaVersionError, DecodeError, RemoteError)
CORRUPT_SAMPLE, CORRUPT_SHARD = "corrupt sample", "corrupt shard"


@dataclass
class StepBatch:
    """One loader batch: the collated training items (None if there were none) and the stream bookkeeping."""

    batch: Any
    consumed: int  # scenarios of the stream this batch used up (trained on or skipped)
    skipped: dict[str, int]
    corrupt: list[tuple[str, str | None, str]] = field(default_factory=list)  # (shard, key or None, reason)
    error: BaseException | None = None  # a data error raised where this batch was made (re-raised by the loop)
    scenario_ids: list[str] = field(default_factory=list)  # of the items trained on (a bad step names them)


def scenario_id_of(item: Any) -> str:
    """The scenario a training item comes from: a Scenario's own id, a window pair's (its anchor's)."""
    found = getattr(item, "scenario_id", None)
    if found is None:
        found = getattr(getattr(item, "anchor", None), "scenario_id", None)
    return "?" if found is None else str(found)


@dataclass(frozen=True)
class Failure:
    """Stands in the item stream for a data error raised while iterating (see `CarryErrors`)."""

    error: BaseException


class CarryErrors(IterableDataset):
    """Iterates `items`; a data error (DATA_ERRORS) becomes a last `Failure` item, so the trainer re-raises the
    original error with its own message — DataLoader re-raises a worker's error as a copy whose message is the
    worker's whole traceback."""

    def __init__(self, items: Iterable[Any]) -> None:
        self.items = items

    def __iter__(self) -> Iterator[Any]:
        try:
            yield from self.items
        except DATA_ERRORS as exc:
            yield Failure(exc)


class SkippingCollate:
    """Loader collate: drop the skip markers (counting them by reason, naming corrupt samples), collate the rest
    with `collate` (the objective's; None: nothing to train on)."""

    def __init__(self, collate: Callable[[list], Any | None]) -> None:
        self.collate = collate

    def __call__(self, items: Sequence[Any]) -> StepBatch:
        failure = next((item for item in items if isinstance(item, Failure)), None)
        markers = (SkippedScenario, SkippedSample, Failure)
        kept = [item for item in items if not isinstance(item, markers)]
        skipped: Counter = Counter()
        corrupt = []
        for item in items:
            if isinstance(item, SkippedScenario):
                skipped[item.reason] += 1
            elif isinstance(item, SkippedSample):
                skipped[CORRUPT_SHARD if item.key is None else CORRUPT_SAMPLE] += 1
                corrupt.append((item.shard, item.key, item.reason))
        if failure is not None:
            return StepBatch(None, len(items), dict(skipped), corrupt, failure.error)
        batch = self.collate(kept) if kept else None
        return StepBatch(batch, len(items), dict(skipped), corrupt, scenario_ids=[scenario_id_of(i) for i in kept])
