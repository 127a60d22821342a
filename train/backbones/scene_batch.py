"""What every family's sample and batch share: one scene's tensors, and scenes concatenated into a flat batch.

A family declares its tensors once (one dataclass of `TensorFields`) and derives its sample from it with
`SceneSample` and its batch with `SceneBatch`. A batch concatenates every tensor field of its samples along its
row dimension; the class says which rows are which: `scene_of_rows` names the batch fields that give the scene of
each row of a group (`agent_batch` of the agents, a family's `lane_batch` of its lanes) and the sample field that
counts that group's rows, `row_pointers` the fields of per-scene offsets [B+1], `row_indices` the sample fields
that hold row numbers of another group (an edge index, a point's polygon) with the dimension they concatenate
along: those are shifted by the rows of the scenes before them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, TypeVar

import torch
from smartpretrain.train.backbones.tensor_fields import TensorFields

Batch = TypeVar("Batch", bound="SceneBatch")


@dataclass(eq=False)
class SceneSample(TensorFields):
    """One featurized scene (CPU tensors)."""

    scenario_id: str


@dataclass(eq=False)
class SceneBatch(TensorFields):
    """Samples concatenated: rows flat across scenes, with the scene of each agent row."""

    scenario_ids: list[str]
    agent_batch: torch.Tensor  # int64 [N] scene of each agent

    scene_of_rows: ClassVar[dict[str, str]] = {"agent_batch": "track_id"}
    row_pointers: ClassVar[dict[str, str]] = {}
    row_indices: ClassVar[dict[str, tuple[str, int]]] = {}

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_ids)

    @classmethod
    def collate(cls: type[Batch], samples: Sequence[SceneSample], **extra: Any) -> Batch:
        """Concatenate `samples` (module doc); `extra` fills the batch's own further fields."""
        if not samples:
            raise ValueError("cannot collate an empty list of samples")
        names = [f.name for f in fields(samples[0]) if f.name not in ("track_id", "scenario_id")]
        dims = {name: cls.row_indices[name][1] if name in cls.row_indices else 0 for name in names}
        _check_shapes(samples, dims)
        counts = {source: torch.tensor([len(getattr(s, source)) for s in samples], dtype=torch.long)
                  for source in {*cls.scene_of_rows.values(), *cls.row_pointers.values(),
                                 *(group for group, _ in cls.row_indices.values())}}
        starts = {source: torch.cat([torch.zeros(1, dtype=torch.long), count.cumsum(0)[:-1]])
                  for source, count in counts.items()}
        out: dict[str, Any] = {}
        for name in names:
            if name in cls.row_indices:
                group, dim = cls.row_indices[name]
                out[name] = torch.cat([getattr(s, name) + starts[group][b] for b, s in enumerate(samples)], dim=dim)
            else:
                out[name] = torch.cat([getattr(s, name) for s in samples])
        scenes = torch.arange(len(samples))
        out.update({name: scenes.repeat_interleave(counts[source]) for name, source in cls.scene_of_rows.items()})
        out.update({name: torch.cat([torch.zeros(1, dtype=torch.long), counts[source].cumsum(0)])
                    for name, source in cls.row_pointers.items()})
        return cls(track_id=[tid for s in samples for tid in s.track_id],
                   scenario_ids=[s.scenario_id for s in samples], **out, **extra)


def _check_shapes(samples: Sequence[SceneSample], dims: dict[str, int]) -> None:
    """Every tensor field has the same shape in every sample outside its row dimension (history and future
    lengths above all); a ValueError naming the first field that does not."""
    for name, dim in dims.items():
        shapes = {tuple(size for d, size in enumerate(getattr(s, name).shape) if d != dim) for s in samples
                  if getattr(s, name).numel()}
        if len(shapes) > 1:
            raise ValueError(f"samples of one batch need the same history/future lengths and per-row shapes, got "
                             f"{name} {sorted(shapes)}")
