"""HiVT's inputs from a Scenario: per-agent displacement histories, agent frames, future labels and lane segments.

Decisions (HiVT's own preprocessing is for AV1 only; these keep its meaning on every dataset):
- History and agents: agent_history.py (the H steps ending at the current step; agents observed at least once in
  them, in source row order); labels: future_targets.py.
- Agent frame: origin = the agent's position at its last observed history step (the current step when valid),
  x axis = HiVT's rule: the direction from the second-last to the last observed history position. It reads steps
  <= the current step only, so it is causal on every dataset and the same for a train/val sample and a test
  sample with the same history. A zero-length displacement has no direction (a parked car whose position repeats
  exactly; atan2(0, 0) = 0 would tie the frame to the scene's axes and break SE(2) invariance), so the latest
  displacement of at least `MIN_FRAME_DISPLACEMENT_M` is used; an agent with none (observed once, or never moved)
  takes the schema heading at its last observed step where `heading_valid` (causal too), else 0.
  `frame_heading="native"` uses the schema heading there instead where the dataset measures it
  (`field_sources.heading` SOURCE: AV2, WOMD) and falls back to HiVT's rule elsewhere (AV1's heading is derived,
  and absent where a track has not moved yet).
- Masking as HiVT: an agent not observed at the current step keeps its local embedding but gets no label, no
  lane edges and no global-interaction edges (`current_valid`).
- Inputs: displacement p[t] - p[t-1] (zero unless both steps are observed; step 0 is always zero) and `bos`, the
  first observed step of each observed run (where HiVT substitutes its learnt begin-of-sequence token).
- Labels: steps current_step+1 .. current_step+F (those the scenario holds), relative to the frame origin in the
  agent frame, valid only where observed and the agent is observed at the current step. A pre-training window has
  none: `y` is zero and `y_valid` all False. `y`/`y_valid` are the truth (what evaluation scores); which agents
  the loss trains on is the model's recipe (`HiVT.has_labels`).
- Lanes: every LANE_CENTERLINE polyline is cut into its segments (point k → k+1): position = start point (as
  HiVT), vector = end - start, with the polyline's is_intersection, turn direction (UNKNOWN → NONE: HiVT has 3
  classes) and has_traffic_control. Segments farther than the local radius from every agent observed at the
  current step can have no lane-agent edge and are dropped here to keep samples small.
- Coordinates stay in the scenario's frame; the model rotates per agent, as HiVT.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from smartpretrain.schema import FieldSource, PolylineType, Scenario, TurnDirection
from smartpretrain.train.backbones.agent_history import AgentHistory
from smartpretrain.train.backbones.future_targets import FutureTargets
from smartpretrain.train.backbones.scene_batch import SceneBatch, SceneSample
from smartpretrain.train.backbones.tensor_fields import TensorFields

# The sample fields that hold the future: everything else must not change when the future is deleted (tests).
LABEL_FIELDS = ("y", "y_valid")
FRAME_HEADINGS = ("displacement", "native")
# Shorter displacements are treated as none: above float32 resolution of coordinates within ~8 km of the origin.
MIN_FRAME_DISPLACEMENT_M = 1e-3


@dataclass(eq=False)
class HiVTTensors(TensorFields):
    """The tensors of one scene or of a batch: N agents, H history steps, F future steps, L lane segments."""

    track_id: list[str]  # [N]
    x: torch.Tensor  # float32 [N, H, 2] displacements, scene frame
    positions: torch.Tensor  # float32 [N, H, 2] scene frame, zero where unobserved
    valid: torch.Tensor  # bool [N, H]
    bos: torch.Tensor  # bool [N, H] first step of an observed run
    origin: torch.Tensor  # float32 [N, 2] agent-frame origin (scene frame)
    heading: torch.Tensor  # float32 [N] agent-frame heading (scene frame)
    current_valid: torch.Tensor  # bool [N] observed at the current step
    y: torch.Tensor  # float32 [N, F, 2] future, agent frame
    y_valid: torch.Tensor  # bool [N, F]
    agent_type: torch.Tensor  # int64 [N] AgentType
    lane_positions: torch.Tensor  # float32 [L, 2] segment start, scene frame
    lane_vectors: torch.Tensor  # float32 [L, 2] segment end - start
    lane_is_intersection: torch.Tensor  # int64 [L] 0/1
    lane_turn_direction: torch.Tensor  # int64 [L] 0 none, 1 left, 2 right
    lane_traffic_control: torch.Tensor  # int64 [L] 0/1


@dataclass(eq=False)
class HiVTSample(HiVTTensors, SceneSample):
    """One featurized scene (CPU tensors)."""


@dataclass(eq=False)
class HiVTBatch(HiVTTensors, SceneBatch):
    """Samples concatenated: agents flat across scenes (scene b owns rows agent_ptr[b]:agent_ptr[b+1])."""

    agent_ptr: torch.Tensor  # int64 [B+1]
    lane_batch: torch.Tensor  # int64 [L] scene of each lane segment
    # The most agents / lane segments of one scene, known on the host from the collate: the widths of the radius
    # graphs' dense blocks without reading them back from the device (None: found on the device, a host read).
    max_agents_per_scene: int | None = None
    max_lanes_per_scene: int | None = None

    scene_of_rows: ClassVar[dict[str, str]] = {"agent_batch": "track_id", "lane_batch": "lane_positions"}
    row_pointers: ClassVar[dict[str, str]] = {"agent_ptr": "track_id"}


def _frame_headings(history: AgentHistory, field_sources: dict[str, int], frame_heading: str) -> np.ndarray:
    """Heading of each kept agent's frame at its last observed history step (module doc)."""
    if frame_heading not in FRAME_HEADINGS:
        raise ValueError(f"frame_heading must be one of {FRAME_HEADINGS}, got {frame_heading!r}")
    if frame_heading == "native" and field_sources.get("heading") == FieldSource.SOURCE:
        return history.at_last(history.headings)
    # HiVT's rule: the latest displacement between consecutive observed history steps (that has a direction).
    valid, positions = history.valid, history.positions
    n, h = valid.shape
    steps_h = np.broadcast_to(np.arange(h), (n, h))
    seen = np.maximum.accumulate(np.where(valid, steps_h, -1), axis=1)
    previous = np.full((n, h), -1)
    previous[:, 1:] = seen[:, :-1]
    rows_h = np.arange(n)[:, None]
    d = positions - positions[rows_h, np.clip(previous, 0, None)]
    moved = valid & (previous >= 0) & (np.hypot(d[..., 0], d[..., 1]) >= MIN_FRAME_DISPLACEMENT_M)
    latest = np.where(moved, steps_h, -1).max(axis=1) if h else np.full(n, -1)
    heading = np.zeros(n, dtype=np.float64)
    has = latest >= 0
    if has.any():
        k = latest[has]
        heading[has] = np.arctan2(d[has, k, 1], d[has, k, 0])
    rest = np.flatnonzero(~has)
    usable = history.at_last(history.heading_valid)[rest]
    heading[rest[usable]] = history.at_last(history.headings)[rest[usable]]
    return heading


def _lane_segments(scenario: Scenario, centres: np.ndarray, radius: float,
                   stride: int = 1) -> dict[str, np.ndarray]:
    """Lane-centreline segments whose start lies within `radius` of some point of `centres` [C, 2].

    `stride` k > 1 joins k consecutive segments into one (point i to point i+k, the lane's last point closing
    it), i.e. lane vectors of about k × the map spacing.
    """
    offsets = scenario.polyline_offsets.astype(np.int64)
    counts = np.diff(offsets)
    owner = np.repeat(np.arange(counts.size), counts)  # polyline of each map point offsets[0]..offsets[-1]-1
    points = scenario.map_points[:, :2].astype(np.float64)
    is_lane = scenario.polyline_type == PolylineType.LANE_CENTERLINE
    start = np.zeros(0, dtype=np.int64)
    end = start
    if owner.size > 1:  # segment k → k+stride where both points belong to the same lane polyline
        local = np.arange(owner.size) - (offsets[owner] - offsets[0])
        last = offsets[owner + 1] - 1 - offsets[0]  # index of each point's polyline's last point
        first = (local % stride == 0) & (np.arange(owner.size) < last) & is_lane[owner]
        start = offsets[0] + np.flatnonzero(first)
        end = np.minimum(start + stride, offsets[0] + last[first])
    if start.size and centres.size:
        d2 = ((points[start, None, :] - centres[None, :, :]) ** 2).sum(-1)
        near = (d2 < radius * radius).any(axis=1)
        start, end = start[near], end[near]
    else:
        start, end = start[:0], end[:0]
    poly = owner[start - offsets[0]]
    turn = scenario.turn_direction[poly].astype(np.int64)
    turn[(turn != TurnDirection.LEFT) & (turn != TurnDirection.RIGHT)] = int(TurnDirection.NONE)
    return {
        "lane_positions": points[start].astype(np.float32),
        "lane_vectors": (points[end] - points[start]).astype(np.float32),
        "lane_is_intersection": scenario.is_intersection[poly].astype(np.int64),
        "lane_turn_direction": turn,
        "lane_traffic_control": scenario.has_traffic_control[poly].astype(np.int64),
    }


def featurize(scenario: Scenario, history_steps: int, future_steps: int, local_radius: float,
              lane_spacing_m: float | None = None, frame_heading: str = "displacement") -> HiVTSample:
    """One scenario (window or downstream sample) → HiVTSample (module doc for every decision)."""
    history = AgentHistory.of(scenario, history_steps)
    valid = history.valid
    bos = valid.copy()
    bos[:, 1:] = valid[:, 1:] & ~valid[:, :-1]
    origin = history.origin
    heading = _frame_headings(history, scenario.field_sources, frame_heading)
    current_valid = history.current_valid

    future = FutureTargets.of(scenario, history, future_steps)
    y_valid = future.valid & current_valid[:, None]
    y = future.in_agent_frames(origin, heading, y_valid, scene_dtype=np.float32)

    stride = 1 if not lane_spacing_m else max(1, int(round(lane_spacing_m / max(scenario.map_spacing_m, 1e-6))))
    lanes = _lane_segments(scenario, origin[current_valid], local_radius, stride)
    return HiVTSample(
        scenario_id=scenario.scenario_id,
        track_id=history.track_id,
        x=torch.from_numpy(history.motion().astype(np.float32)),
        positions=torch.from_numpy(history.positions.astype(np.float32)),
        valid=torch.from_numpy(valid),
        bos=torch.from_numpy(bos),
        origin=torch.from_numpy(origin.astype(np.float32)),
        heading=torch.from_numpy(heading.astype(np.float32)),
        current_valid=torch.from_numpy(current_valid),
        y=torch.from_numpy(y),
        y_valid=torch.from_numpy(y_valid),
        agent_type=torch.from_numpy(history.agent_type.astype(np.int64)),
        **{name: torch.from_numpy(value) for name, value in lanes.items()},
    )


def collate(samples: Sequence[HiVTSample]) -> HiVTBatch:
    """Concatenate samples (same H and F) into one flat batch with per-scene offsets."""
    return HiVTBatch.collate(samples, max_agents_per_scene=max((s.num_agents for s in samples), default=0),
                             max_lanes_per_scene=max((len(s.lane_positions) for s in samples), default=0))
