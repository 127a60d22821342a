"""QCNet's inputs from a Scenario: per-step agent states, each agent's frame, future labels and the map polygons.

Decisions (QCNet's preprocessing is for AV2; these keep its meaning on every dataset):
- History and agents: agent_history.py (the H steps ending at the current step; agents observed at least once in
  them, in source row order); labels (`y`, `y_valid`): future_targets.py, the only reader of later steps.
- Headings: QCNet reads a heading at every step (its relative encodings are all taken against headings). Where
  the schema has none at an observed step (`heading_valid` False: AV1 before a track first moves), the nearest
  history step's heading that exists is used (held forward, then back from the first one; all inside the
  history, so causal); an agent without any takes the direction of its latest history displacement of at least
  1 mm, else 0 (a track that never moved has no direction; only then is the scene's own axis used).
- Velocity: the schema's where `velocity_valid`, else 0 (AV1's first observation of a track).
- Encoder step mask (`step_valid`): observed at the step and at the step before it, as QCNet's vector
  representation (the motion vector needs both); the first history step is never valid.
- Agent frame (`origin`, `heading`, what predictions and labels are in): the position and heading at the last
  observed history step, which is the current step for every agent QCNet predicts (`current_valid`): QCNet's own
  frame at the current step.
- Labels: steps current_step+1 .. current_step+F that the scenario holds, in the agent frame, valid only where
  observed and the agent is observed at the current step (QCNet's predict mask). A pre-training window has none.
- Map: polygons.py (typed polylines and edges → polygons, points and typed polygon edges), the whole map.
- Categorical codes (agent, point types, intersection flag): vocabulary.py, per parity mode (`parity="official"`:
  the official AV2 codes, what the official embedding tables are indexed by). The rules above are the same under
  both modes (the point order inside a lane polygon aside, polygons.py); with parity=official they give the
  official preprocessing's inputs on AV2 (tests/train/backbones/qcnet/test_qcnet_golden.py compares them field by
  field), except that an agent observed at the current step gets queries whether or not it has a future label
  (the official rule reads the labels; model.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.agent_history import AgentHistory
from smartpretrain.train.backbones.future_targets import FutureTargets
from smartpretrain.train.backbones.parity import DEFAULT_PARITY
from smartpretrain.train.backbones.qcnet.polygons import map_polygons
from smartpretrain.train.backbones.qcnet.vocabulary import vocabulary
from smartpretrain.train.backbones.scene_batch import SceneBatch, SceneSample
from smartpretrain.train.backbones.tensor_fields import TensorFields

LABEL_FIELDS = ("y", "y_valid")
MIN_DISPLACEMENT_M = 1e-3


@dataclass(eq=False)
class QCNetTensors(TensorFields):
    """Tensors of one scene or a batch: N agents, H history steps, F future steps, L polygons, P points."""

    track_id: list[str]  # [N]
    positions: torch.Tensor  # float32 [N, H, 2] scene frame, zero where unobserved
    headings: torch.Tensor  # float32 [N, H] (module doc: filled where the schema has none)
    velocities: torch.Tensor  # float32 [N, H, 2]
    valid: torch.Tensor  # bool [N, H] observed
    step_valid: torch.Tensor  # bool [N, H] observed at the step and the one before (encoder mask)
    agent_type: torch.Tensor  # int64 [N] AgentType (official codes under parity=official: vocabulary.py)
    origin: torch.Tensor  # float32 [N, 2] agent frame origin
    heading: torch.Tensor  # float32 [N] agent frame heading
    current_valid: torch.Tensor  # bool [N]
    y: torch.Tensor  # float32 [N, F, 2] agent frame
    y_valid: torch.Tensor  # bool [N, F]
    pl_position: torch.Tensor  # float32 [L, 2]
    pl_orientation: torch.Tensor  # float32 [L]
    pl_type: torch.Tensor  # int64 [L]
    pl_intersection: torch.Tensor  # int64 [L]
    pt_position: torch.Tensor  # float32 [P, 2]
    pt_orientation: torch.Tensor  # float32 [P]
    pt_magnitude: torch.Tensor  # float32 [P]
    pt_type: torch.Tensor  # int64 [P]
    pt_side: torch.Tensor  # int64 [P]
    pt_polygon: torch.Tensor  # int64 [P] polygon row of each point
    pl_edge_index: torch.Tensor  # int64 [2, E] typed polygon edges (source, destination)
    pl_edge_type: torch.Tensor  # int64 [E]


@dataclass(eq=False)
class QCNetSample(QCNetTensors, SceneSample):
    """One featurized scene (CPU tensors)."""


@dataclass(eq=False)
class QCNetBatch(QCNetTensors, SceneBatch):
    """Samples concatenated; scene b owns agent rows agent_ptr[b]:agent_ptr[b+1]; index fields are offset."""

    agent_ptr: torch.Tensor  # int64 [B+1]
    pl_batch: torch.Tensor  # int64 [L]

    scene_of_rows: ClassVar[dict[str, str]] = {"agent_batch": "track_id", "pl_batch": "pl_position"}
    row_pointers: ClassVar[dict[str, str]] = {"agent_ptr": "track_id"}
    row_indices: ClassVar[dict[str, tuple[str, int]]] = {"pt_polygon": ("pl_position", 0),
                                                         "pl_edge_index": ("pl_position", 1)}


def _fill_headings(heading: np.ndarray, has: np.ndarray, positions: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Headings at every history step from the steps that have one (module doc)."""
    n, h = has.shape
    steps = np.broadcast_to(np.arange(h), (n, h))
    rows = np.arange(n)[:, None]
    last = np.maximum.accumulate(np.where(has, steps, -1), axis=1)  # latest step <= t with a heading
    first = np.where(has.any(axis=1), np.argmax(has, axis=1), -1)
    source = np.where(last >= 0, last, first[:, None])
    out = np.where(source >= 0, heading[rows, np.clip(source, 0, None)], 0.0)
    none = np.flatnonzero(first < 0)
    for i in none:  # few agents: no heading anywhere in the history
        obs = np.flatnonzero(valid[i])
        d = positions[i, obs[1:]] - positions[i, obs[:-1]] if obs.size > 1 else np.zeros((0, 2))
        moved = np.flatnonzero(np.hypot(d[:, 0], d[:, 1]) >= MIN_DISPLACEMENT_M)
        out[i] = np.arctan2(d[moved[-1], 1], d[moved[-1], 0]) if moved.size else 0.0
    return np.where(valid, out, 0.0)


def _tensor(array: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A numpy array as a tensor (its own memory), optionally cast."""
    tensor = torch.from_numpy(np.ascontiguousarray(array))
    return tensor.to(dtype) if dtype is not None else tensor


def featurize(scenario: Scenario, history_steps: int, future_steps: int,
              max_boundary_offset_m: float = 5.0, parity: str = DEFAULT_PARITY) -> QCNetSample:
    """One scenario (window or downstream sample) → QCNetSample (module doc)."""
    codes = vocabulary(parity)
    history = AgentHistory.of(scenario, history_steps)
    valid, positions = history.valid, history.positions
    headings = _fill_headings(history.headings, history.heading_valid & valid, positions, valid)
    velocities = np.where((history.velocity_valid & valid)[..., None], history.velocities, 0.0)
    origin = history.origin
    heading = history.at_last(headings)
    current_valid = history.current_valid

    future = FutureTargets.of(scenario, history, future_steps)
    y_valid = future.valid & current_valid[:, None]
    y = future.in_agent_frames(origin, heading, y_valid)

    polygons = map_polygons(scenario, max_boundary_offset_m, parity)
    return QCNetSample(
        scenario_id=scenario.scenario_id,
        track_id=history.track_id,
        positions=_tensor(positions, torch.float32),
        headings=_tensor(headings, torch.float32),
        velocities=_tensor(velocities, torch.float32),
        valid=_tensor(valid),
        step_valid=_tensor(history.both_observed()),
        agent_type=_tensor(codes.agent_codes[history.agent_type.astype(np.int64)]),
        origin=_tensor(origin, torch.float32),
        heading=_tensor(heading, torch.float32),
        current_valid=_tensor(current_valid),
        y=_tensor(y, torch.float32),
        y_valid=_tensor(y_valid),
        pl_position=_tensor(polygons.position),
        pl_orientation=_tensor(polygons.orientation),
        pl_type=_tensor(polygons.polygon_type),
        pl_intersection=_tensor(codes.intersection_codes[polygons.intersection]),
        pt_position=_tensor(polygons.point_position),
        pt_orientation=_tensor(polygons.point_orientation),
        pt_magnitude=_tensor(polygons.point_magnitude),
        pt_type=_tensor(codes.point_codes[polygons.point_type]),
        pt_side=_tensor(polygons.point_side),
        pt_polygon=_tensor(polygons.point_polygon),
        pl_edge_index=_tensor(polygons.edge_index),
        pl_edge_type=_tensor(polygons.edge_type),
    )


def collate(samples: Sequence[QCNetSample]) -> QCNetBatch:
    """Concatenate samples (same H and F) into one flat batch; polygon indices are offset per scene."""
    return QCNetBatch.collate(samples)
