"""The fixed held-out set the probes read: scenarios, one window pair per scenario, the probe horizons.

Fixed so that probes at different steps of a run (or of different runs) are comparable: the first `limit`
scenarios of the shard sets in stream order (no shuffle), each scenario's window pair drawn from a generator seeded
by the scenario's identity (train/data/pairs.py's `pair_rng`, epoch 0). Horizons are seconds, turned into steps
with each scenario's own dt, so datasets with different step lengths probe the same futures.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from smartpretrain.schema import Scenario
from smartpretrain.train.data.downstream import future_steps_of
from smartpretrain.train.data.pairs import pair_rng
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.data.views import WindowPair, draw_window_starts, pair_at

PROBE_HORIZONS_S = (1.0, 2.0, 3.0)


@dataclass
class HeldOutSet:
    """`scenarios`: what the linear probe and the health read (those with a future); `pairs`: what retrieval reads.
    `skipped` counts, by reason, what a probe could not use."""

    scenarios: list[Scenario]
    pairs: list[WindowPair]
    history: int
    horizons_s: tuple[float, ...] = PROBE_HORIZONS_S
    skipped: Counter = field(default_factory=Counter)

    @classmethod
    def load(cls, shards: list[str], history: int, *, limit: int = 128, seed: int = 0,
             horizons_s: tuple[float, ...] = PROBE_HORIZONS_S, skip_corrupt: bool = False) -> HeldOutSet:
        """Read the first `limit` scenarios of `shards`; `history` is the backbone's window length H."""
        if limit < 2:
            raise ValueError(f"the probes need at least 2 held-out scenarios, got limit={limit}")
        scenarios: list[Scenario] = []
        pairs: list[WindowPair] = []
        skipped: Counter = Counter()
        read = 0
        for scenario in ShardStream(list(shards), shuffle_buffer=1, seed=seed, skip_corrupt=skip_corrupt):
            if future_steps_of(scenario) * scenario.dt + 1e-9 >= max(horizons_s):
                scenarios.append(scenario)
            else:
                skipped["linear probe: future shorter than the last horizon"] += 1
            starts = draw_window_starts(scenario.num_native_steps, history, pair_rng(seed, 0, scenario))
            pair = None if starts is None else pair_at(scenario, starts[0], starts[1], history)
            if pair is None:
                skipped["retrieval: " + ("too short for two windows" if starts is None
                                         else "no agent valid over both windows")] += 1
            else:
                pairs.append(pair)
            read += 1
            if read == limit:
                break
        return cls(scenarios, pairs, history, tuple(horizons_s), skipped)

    def horizon_steps(self, scenario: Scenario) -> list[int]:
        """The horizons in steps after the current one, at this scenario's dt."""
        return [max(1, round(h / scenario.dt)) for h in self.horizons_s]
