"""Window pairs → one batch for SmartPretrain: both windows featurized and collated by the backbone itself.

The backbone decides its own layout: which agents it keeps and in which order its `encode` returns them. So the
training agents of each pair are found in `encode`'s output only through `backbone.agent_index(batch)`, by
(scene in batch, track id) — never by assuming the window's row order. A training agent the backbone dropped in
either window loses its positive (or its anchor) and is dropped from the pair, both rows and its reconstruction
target together; a pair left with no training agent still keeps its windows, whose agents are context for the
others' encodings.

The reconstruction target of a training agent is its window t' in the frame of the backbone's own predictions at
the anchor's last step: the pose `agent_index(anchor)` gives for its row (HiVT: its last observed displacement).
A decoder reading a frame-invariant embedding can only reproduce a target in a frame the encoder itself sees.

Each training agent also carries its scenario's source dataset, as an integer code into the batch's `sources`
table (the run's, data/sources.py: the same on every rank), so the losses can be followed per dataset.

For DataLoader workers, pass `functools.partial(collate_pair_batch, backbone)` (a top-level function, picklable;
`make_collate` builds it). The backbone is pickled with it under the spawn start method, weights included, and
only its featurize/collate/agent_index are used there.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from smartpretrain.train.backbones.base import AgentIndex, Backbone
from smartpretrain.train.data.sources import source_codes
from smartpretrain.train.data.views import WindowPair
from smartpretrain.train.frames import to_agent_frame


@dataclass
class PairBatch:
    """A collated batch of window pairs.

    `anchor` / `target`: the backbone's batches of windows t / t' (one scene per pair, in pair order).
    Per training agent (N rows, in pair order, then the pair's `train_track_ids` order): `anchor_rows` /
    `target_rows` [N] int64 = its row in `encode(anchor)` / `encode(target)`; `recon_target` [N, H, 2] float32
    (window t' in the backbone's frame of the agent at the anchor's last step, module doc); `gap_s` [N] float32 =
    (t' - t)·dt in seconds (decoder input, independent of each dataset's step length); `scene` [N] int64 (pair
    index); `source` [N] int64 (its scenario's dataset, a code into `sources`, the code → name table); `track_ids`.
    `num_dropped`: training agents the backbone dropped from a window (so dropped from the losses).
    """

    anchor: Any
    target: Any
    anchor_rows: torch.Tensor
    target_rows: torch.Tensor
    recon_target: torch.Tensor
    gap_s: torch.Tensor
    scene: torch.Tensor
    track_ids: list[str]
    num_scenes: int
    scenario_ids: list[str]
    source: torch.Tensor
    sources: tuple[str, ...]
    num_dropped: int = 0

    @property
    def num_agents(self) -> int:
        return int(self.anchor_rows.shape[0])

    def to(self, device: torch.device | str, backbone: Backbone) -> PairBatch:
        """A copy on `device` (the backbone moves its own batches); the input stays as it was. Copies are
        non_blocking: from pinned memory (the loader's, on CUDA) they overlap with queued work."""
        device = torch.device(device)
        return PairBatch(
            anchor=backbone.to_device(self.anchor, device),
            target=backbone.to_device(self.target, device),
            anchor_rows=self.anchor_rows.to(device, non_blocking=True),
            target_rows=self.target_rows.to(device, non_blocking=True),
            recon_target=self.recon_target.to(device, non_blocking=True),
            gap_s=self.gap_s.to(device, non_blocking=True),
            scene=self.scene.to(device, non_blocking=True),
            source=self.source.to(device, non_blocking=True),
            sources=self.sources,
            track_ids=list(self.track_ids),
            num_scenes=self.num_scenes,
            scenario_ids=list(self.scenario_ids),
            num_dropped=self.num_dropped,
        )


def _row_lookup(index: AgentIndex) -> dict[tuple[int, str], int]:
    """(scene, track id) → row of `encode(batch)`; a duplicate key is a backbone bug, reported."""
    scenes = index.scene.tolist()
    if len(scenes) != len(index.track_id):
        raise ValueError(f"agent_index names {len(index.track_id)} track ids for {len(scenes)} rows")
    lookup: dict[tuple[int, str], int] = {}
    for row, key in enumerate(zip(scenes, index.track_id)):
        if key in lookup:
            raise ValueError(f"agent_index names (scene, track id) {key} twice")
        lookup[key] = row
    return lookup


def collate_pair_batch(backbone: Backbone, pairs: Sequence[WindowPair],
                       sources: Sequence[str] | None = None) -> PairBatch:
    """Featurize and collate both windows of every pair with `backbone`, and map training agents to rows.
    `sources`: the run's dataset table (None: the datasets of these pairs, in order of appearance)."""
    if not pairs:
        raise ValueError("cannot collate an empty list of pairs")
    anchor = backbone.collate([backbone.featurize(p.anchor) for p in pairs])
    target = backbone.collate([backbone.featurize(p.target) for p in pairs])
    anchor_index = backbone.agent_index(anchor)
    anchor_lookup = _row_lookup(anchor_index)
    target_lookup = _row_lookup(backbone.agent_index(target))
    anchor_rows: list[int] = []
    target_rows: list[int] = []
    scenes: list[int] = []
    gaps: list[float] = []
    track_ids: list[str] = []
    targets: list[np.ndarray] = []
    dropped = 0
    for b, pair in enumerate(pairs):
        for k, tid in enumerate(pair.train_track_ids):
            a_row, t_row = anchor_lookup.get((b, tid)), target_lookup.get((b, tid))
            if a_row is None or t_row is None:
                dropped += 1
                continue
            anchor_rows.append(a_row)
            target_rows.append(t_row)
            scenes.append(b)
            gaps.append(pair.gap * pair.anchor.dt)
            track_ids.append(tid)
            targets.append(pair.target_xy[k])
    table = tuple(dict.fromkeys(p.anchor.dataset for p in pairs)) if sources is None else tuple(sources)
    codes = source_codes([pairs[b].anchor.dataset for b in scenes], table)
    history = pairs[0].history
    if targets:
        rows = torch.tensor(anchor_rows, dtype=torch.int64)
        recon = to_agent_frame(np.stack(targets), anchor_index.origin[rows].numpy(), anchor_index.heading[rows].numpy())
    else:
        recon = np.zeros((0, history, 2), np.float32)
    return PairBatch(
        anchor=anchor,
        target=target,
        anchor_rows=torch.tensor(anchor_rows, dtype=torch.int64),
        target_rows=torch.tensor(target_rows, dtype=torch.int64),
        recon_target=torch.from_numpy(recon),
        gap_s=torch.tensor(gaps, dtype=torch.float32),
        scene=torch.tensor(scenes, dtype=torch.int64),
        source=codes,
        sources=table,
        track_ids=track_ids,
        num_scenes=len(pairs),
        scenario_ids=[p.anchor.scenario_id for p in pairs],
        num_dropped=dropped,
    )


def make_collate(backbone: Backbone,
                 sources: Sequence[str] | None = None) -> Callable[[Sequence[WindowPair]], PairBatch]:
    """`collate_fn` for a DataLoader (picklable: a partial of a top-level function)."""
    return functools.partial(collate_pair_batch, backbone, sources=None if sources is None else tuple(sources))
