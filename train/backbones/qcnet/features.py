"""QCNet's inputs from a Scenario: per-step agent states, each agent's frame, future labels and the map polygons.

Decisions (QCNet's preprocessing is for AV2; these keep its meaning on every dataset):
- History = steps current_step-H+1 .. current_step; steps before 0 are unobserved. Agents observed at least once
  in it are kept, in source row order (the window's leak rule, base.py). Nothing after the current step is read
  except the labels (`y`, `y_valid`).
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

import numpy as np
import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.parity import DEFAULT_PARITY
from smartpretrain.train.backbones.qcnet.polygons import map_polygons
from smartpretrain.train.backbones.qcnet.vocabulary import vocabulary
from smartpretrain.train.backbones.tensor_fields import TensorFields
from smartpretrain.train.frames import to_agent_frame

AGENT_FIELDS = ("positions", "headings", "velocities", "valid", "step_valid", "agent_type", "origin", "heading",
                "current_valid", "y", "y_valid")
POLYGON_FIELDS = ("pl_position", "pl_orientation", "pl_type", "pl_intersection")
POINT_FIELDS = ("pt_position", "pt_orientation", "pt_magnitude", "pt_type", "pt_side")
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
class QCNetSample(QCNetTensors):
    scenario_id: str


@dataclass(eq=False)
class QCNetBatch(QCNetTensors):
    """Samples concatenated; scene b owns agent rows agent_ptr[b]:agent_ptr[b+1]; index fields are offset."""

    scenario_ids: list[str]
    agent_batch: torch.Tensor  # int64 [N]
    agent_ptr: torch.Tensor  # int64 [B+1]
    pl_batch: torch.Tensor  # int64 [L]

    @property
    def num_scenes(self) -> int:
        return len(self.scenario_ids)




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
    horizon = scenario.valid.shape[1]
    current = scenario.current_step
    steps = np.arange(current - history_steps + 1, current + 1)
    inside = (steps >= 0) & (steps < horizon)
    hist = steps[inside]
    all_valid = np.zeros((scenario.num_agents, history_steps), dtype=bool)
    all_valid[:, inside] = scenario.valid[:, hist]
    rows = np.flatnonzero(all_valid.any(axis=1))
    n = rows.size
    valid = all_valid[rows]

    def history(array: np.ndarray, fill_shape: tuple[int, ...]) -> np.ndarray:
        out = np.zeros((n, history_steps, *fill_shape), dtype=np.float64)
        out[:, inside] = array[rows][:, hist]
        return out

    positions = history(scenario.position[..., :2], (2,))
    positions[~valid] = 0.0
    has_heading = np.zeros((n, history_steps), dtype=bool)
    has_heading[:, inside] = scenario.heading_valid[rows][:, hist]
    has_heading &= valid
    headings = _fill_headings(history(scenario.heading, ()), has_heading, positions, valid)
    has_velocity = np.zeros((n, history_steps), dtype=bool)
    has_velocity[:, inside] = scenario.velocity_valid[rows][:, hist]
    velocities = np.where((has_velocity & valid)[..., None], history(scenario.velocity, (2,)), 0.0)
    step_valid = valid.copy()
    step_valid[:, 0] = False
    step_valid[:, 1:] &= valid[:, :-1]

    last = history_steps - 1 - np.argmax(valid[:, ::-1], axis=1) if n else np.zeros(0, dtype=np.int64)
    origin = positions[np.arange(n), last]
    heading = headings[np.arange(n), last]
    current_valid = valid[:, -1]

    fsteps = np.arange(current + 1, current + 1 + future_steps)
    f_inside = fsteps < horizon
    y_valid = np.zeros((n, future_steps), dtype=bool)
    future_xy = np.zeros((n, future_steps, 2), dtype=np.float64)
    if f_inside.any():
        y_valid[:, f_inside] = scenario.valid[rows][:, fsteps[f_inside]]
        future_xy[:, f_inside] = scenario.position[rows][:, fsteps[f_inside], :2]
    y_valid &= current_valid[:, None]
    y = to_agent_frame(future_xy, origin, heading) if n else np.zeros((0, future_steps, 2), np.float32)
    y[~y_valid] = 0.0

    polygons = map_polygons(scenario, max_boundary_offset_m, parity)

    return QCNetSample(
        scenario_id=scenario.scenario_id,
        track_id=[scenario.track_id[i] for i in rows],
        positions=_tensor(positions, torch.float32),
        headings=_tensor(headings, torch.float32),
        velocities=_tensor(velocities, torch.float32),
        valid=_tensor(valid),
        step_valid=_tensor(step_valid),
        agent_type=_tensor(codes.agent_codes[scenario.agent_type[rows].astype(np.int64)]),
        origin=_tensor(origin, torch.float32),
        heading=_tensor(heading, torch.float32),
        current_valid=_tensor(current_valid.copy()),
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
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    shapes = {tuple(s.positions.shape[1:2]) + tuple(s.y.shape[1:2]) for s in samples}
    if len(shapes) > 1:
        raise ValueError(f"samples of one batch need the same history/future lengths, got {sorted(shapes)}")
    agents = torch.tensor([s.num_agents for s in samples], dtype=torch.long)
    polygons = torch.tensor([s.pl_position.shape[0] for s in samples], dtype=torch.long)
    pl_start = torch.cat([torch.zeros(1, dtype=torch.long), polygons.cumsum(0)[:-1]])
    scenes = torch.arange(len(samples))
    cat = {name: torch.cat([getattr(s, name) for s in samples]) for name in AGENT_FIELDS + POLYGON_FIELDS
           + POINT_FIELDS}
    return QCNetBatch(
        track_id=[tid for s in samples for tid in s.track_id],
        scenario_ids=[s.scenario_id for s in samples],
        agent_batch=scenes.repeat_interleave(agents),
        agent_ptr=torch.cat([torch.zeros(1, dtype=torch.long), agents.cumsum(0)]),
        pl_batch=scenes.repeat_interleave(polygons),
        pt_polygon=torch.cat([s.pt_polygon + pl_start[b] for b, s in enumerate(samples)]),
        pl_edge_index=torch.cat([s.pl_edge_index + pl_start[b] for b, s in enumerate(samples)], dim=1),
        pl_edge_type=torch.cat([s.pl_edge_type for s in samples]),
        **cat,
    )
