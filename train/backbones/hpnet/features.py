"""HPNet's inputs from a Scenario: per-step agent states, the lanes around the history, and the future labels.

Decisions (HPNet's own preprocessing is for AV1 only; these keep its meaning on every dataset):
- History and agents: agent_history.py (the H steps ending at the current step; agents observed at least once in
  them, in source row order); labels: future_targets.py.
- Per step, as the official features: the position, the length of the motion p[t] - p[t-1] (zero unless both steps
  are observed) and a heading, the frame of every prediction made at that step. The official heading is the
  direction of that motion (zero where it has none, which ties a parked car's frame to the scene's axes); here it
  is the direction of the latest motion of at least `MIN_MOTION_M` up to that step (between consecutive observed
  steps), else the dataset's heading at that step where `heading_valid`, else 0. It reads steps <= that step only.
- Agent frame (`agent_index`, labels): the agent's position and heading at its last observed history step (the
  current step when observed): the frame of HPNet's prediction at the current step.
- Lanes (HPNet's map tokens) are the LANE_CENTERLINE polylines with at least two points and a point within
  `map_radius` of an observed history position of a kept agent (the official crop is the bounding box of those
  positions plus the same margin; a radius keeps the crop invariant to rotating the scene). A lane's position and
  heading are its centreline at the middle point (index ⌊segments/2⌋, as the official), its length the sum of its
  segments; is_intersection, turn direction (UNKNOWN → NONE: HPNet has 3 classes, fed as 0/1/2 like the
  official) and traffic control as numbers. Its centreline segments (midpoint, heading, length) are the map
  encoder's point tokens. Lane-lane edges (lanes.py): adjacent (left/right neighbours), and predecessors and
  successors reachable in 1..num_hops hops.
- Labels: `future` = steps current_step+1 .. current_step+F in the scene frame with their observation mask
  (`future_valid`): with the history they give every history step's target (HPNet supervises the prediction made
  at each history step). `y` / `y_valid` = the same future in the agent frame, valid only where the agent is
  observed at the current step: what evaluation scores. A pre-training window has none.
- Coordinates stay in the scenario's frame; the model expresses every relation in the receiving token's frame.

`parity="official"` (model.py) applies the official ArgoverseV1Dataset's rules instead, each causal as above:
agents ordered by their first observed history step (the official order of first appearance in the CSV; ties
keep the source row order, since the schema does not keep the CSV's row order within a timestamp); the step
heading is the direction of that step's own motion and 0 where it has none (the step or its predecessor
unobserved, or no displacement); lanes are those whose centreline bounding box overlaps the square around the
centre of the observed history positions' bounding box, of half-side the larger half-extent plus `map_radius`
(the official margin; argoverse-api's `get_lane_ids_in_xy_bbox` over each lane's bounds), a superset of the radius
crop. The agent set is the same under both (observed at least once in the history).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from smartpretrain.schema import PolylineType, Scenario, TurnDirection
from smartpretrain.train.backbones.agent_history import AgentHistory
from smartpretrain.train.backbones.future_targets import FutureTargets
from smartpretrain.train.backbones.hpnet.lanes import lane_graph, lanes_in_box, lanes_near
from smartpretrain.train.backbones.scene_batch import SceneBatch, SceneSample
from smartpretrain.train.backbones.tensor_fields import TensorFields

# The sample fields that hold the future: everything else must not change when the future is deleted (tests).
LABEL_FIELDS = ("future", "future_valid", "y", "y_valid")
# Shorter motions have no direction (float32 resolution of coordinates within a few km of the origin).
MIN_MOTION_M = 1e-3


@dataclass(eq=False)
class HPNetTensors(TensorFields):
    """The tensors of one scene or of a batch: N agents, H history steps, F future steps, L lanes, C centreline
    segments, E lane-lane edges."""

    track_id: list[str]  # [N]
    positions: torch.Tensor  # float32 [N, H, 2] scene frame, zero where unobserved
    valid: torch.Tensor  # bool [N, H]
    motion_length: torch.Tensor  # float32 [N, H] |p[t] - p[t-1]|, zero unless both observed
    step_heading: torch.Tensor  # float32 [N, H] frame heading of each step (module doc)
    origin: torch.Tensor  # float32 [N, 2] agent frame: position at the last observed step
    heading: torch.Tensor  # float32 [N] agent frame: heading at the last observed step
    current_valid: torch.Tensor  # bool [N] observed at the current step
    future: torch.Tensor  # float32 [N, F, 2] scene frame (label)
    future_valid: torch.Tensor  # bool [N, F] (label)
    y: torch.Tensor  # float32 [N, F, 2] future in the agent frame (label)
    y_valid: torch.Tensor  # bool [N, F] (label; False unless current_valid)
    lane_position: torch.Tensor  # float32 [L, 2]
    lane_heading: torch.Tensor  # float32 [L]
    lane_attributes: torch.Tensor  # float32 [L, 4] length, is_intersection, turn direction 0/1/2, traffic control
    segment_position: torch.Tensor  # float32 [C, 2] centreline segment midpoints
    segment_heading: torch.Tensor  # float32 [C]
    segment_length: torch.Tensor  # float32 [C]
    segment_lane: torch.Tensor  # int64 [C] lane of each segment (row of this sample's / batch's lanes)
    lane_edge_index: torch.Tensor  # int64 [2, E] (source lane, destination lane)
    lane_edge_hop: torch.Tensor  # float32 [E] 1 for adjacent, k for a k-hop predecessor/successor
    lane_edge_type: torch.Tensor  # int64 [E] 0 adjacent, 1 predecessor, 2 successor


@dataclass(eq=False)
class HPNetSample(HPNetTensors, SceneSample):
    """One featurized scene (CPU tensors)."""


@dataclass(eq=False)
class HPNetBatch(HPNetTensors, SceneBatch):
    """Samples concatenated: agents flat across scenes (scene b owns rows agent_ptr[b]:agent_ptr[b+1]); lane
    indices (`segment_lane`, `lane_edge_index`) shifted to the batch's lane rows."""

    agent_ptr: torch.Tensor  # int64 [B+1]
    lane_batch: torch.Tensor  # int64 [L] scene of each lane

    scene_of_rows: ClassVar[dict[str, str]] = {"agent_batch": "track_id", "lane_batch": "lane_position"}
    row_pointers: ClassVar[dict[str, str]] = {"agent_ptr": "track_id"}
    row_indices: ClassVar[dict[str, tuple[str, int]]] = {"segment_lane": ("lane_position", 0),
                                                         "lane_edge_index": ("lane_position", 1)}


def step_headings(history: AgentHistory) -> np.ndarray:
    """Heading [N, H] of every kept agent's frame at each history step (module doc), from steps <= it only."""
    valid, positions = history.valid, history.positions
    n, h = valid.shape
    steps_h = np.broadcast_to(np.arange(h), (n, h))
    seen = np.maximum.accumulate(np.where(valid, steps_h, -1), axis=1)
    previous = np.full((n, h), -1)
    previous[:, 1:] = seen[:, :-1]  # the observed step before each step
    rows_h = np.arange(n)[:, None]
    d = positions - positions[rows_h, np.clip(previous, 0, None)]
    moved = valid & (previous >= 0) & (np.hypot(d[..., 0], d[..., 1]) >= MIN_MOTION_M)
    latest = np.maximum.accumulate(np.where(moved, steps_h, -1), axis=1)  # latest motion up to each step
    heading = np.zeros((n, h), dtype=np.float64)
    has = latest >= 0
    rr, ss = np.nonzero(has)
    k = latest[rr, ss]
    heading[rr, ss] = np.arctan2(d[rr, k, 1], d[rr, k, 0])
    fallback = ~has & history.heading_valid
    heading[fallback] = history.headings[fallback]
    heading[~valid] = 0.0
    return heading


def official_step_headings(valid: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """parity=official: heading [N, H] = the direction of each step's own motion `motion` [N, H, 2] (zero where
    the step or its predecessor is unobserved), 0 where there is none (atan2(0, 0))."""
    return np.where(valid, np.arctan2(motion[..., 1], motion[..., 0]), 0.0)


def first_appearance_order(valid: np.ndarray) -> np.ndarray:
    """parity=official: the permutation of agents by first observed history step, ties in source row order."""
    return np.argsort(np.argmax(valid, axis=1), kind="stable")


def lane_tokens(scenario: Scenario, centres: np.ndarray, radius: float, num_hops: int,
                official_crop: bool = False) -> dict[str, np.ndarray]:
    """Lanes around `centres` [P, 2] (observed history positions) as HPNet's lane and centreline-segment tokens:
    within `radius` of a centre, or (`official_crop`) overlapping their bounding box grown by `radius`."""
    offsets = scenario.polyline_offsets.astype(np.int64)
    counts = np.diff(offsets)
    candidates = np.flatnonzero((scenario.polyline_type == PolylineType.LANE_CENTERLINE) & (counts >= 2))
    points = scenario.map_points[:, :2].astype(np.float64)
    crop = lanes_in_box if official_crop else lanes_near
    lanes = crop(points, offsets, candidates, centres, radius)
    positions, headings, attributes = [], [], []
    seg_pos, seg_heading, seg_length, seg_lane = [], [], [], []
    for row, lane in enumerate(lanes):
        line = points[offsets[lane]:offsets[lane + 1]]
        vectors = line[1:] - line[:-1]
        lengths = np.hypot(vectors[:, 0], vectors[:, 1])
        middle = (len(line) - 1) // 2
        positions.append(line[middle])
        headings.append(np.arctan2(*(line[middle + 1] - line[middle])[::-1]))
        turn = int(scenario.turn_direction[lane])
        turn = turn if turn in (TurnDirection.LEFT, TurnDirection.RIGHT) else int(TurnDirection.NONE)
        attributes.append((lengths.sum(), float(scenario.is_intersection[lane]), float(turn),
                           float(scenario.has_traffic_control[lane])))
        seg_pos.append((line[1:] + line[:-1]) / 2)
        seg_heading.append(np.arctan2(vectors[:, 1], vectors[:, 0]))
        seg_length.append(lengths)
        seg_lane.append(np.full(len(vectors), row, dtype=np.int64))
    edges, hops, types = lane_graph(scenario, lanes, num_hops)

    def stacked(parts: list[np.ndarray], shape: tuple[int, ...], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype=dtype)

    return {
        "lane_position": np.asarray(positions, dtype=np.float32).reshape(-1, 2),
        "lane_heading": np.asarray(headings, dtype=np.float32).reshape(-1),
        "lane_attributes": np.asarray(attributes, dtype=np.float32).reshape(-1, 4),
        "segment_position": stacked(seg_pos, (0, 2), np.float32),
        "segment_heading": stacked(seg_heading, (0,), np.float32),
        "segment_length": stacked(seg_length, (0,), np.float32),
        "segment_lane": stacked(seg_lane, (0,), np.int64),
        "lane_edge_index": edges, "lane_edge_hop": hops, "lane_edge_type": types,
    }


def featurize(scenario: Scenario, history_steps: int, future_steps: int, map_radius: float,
              num_hops: int, parity: str = "project") -> HPNetSample:
    """One scenario (window or downstream sample) → HPNetSample (module doc for every decision, `parity` too)."""
    official = parity == "official"
    history = AgentHistory.of(scenario, history_steps)
    if official:
        history = history.take(first_appearance_order(history.valid))
    valid, positions = history.valid, history.positions
    motion = history.motion()
    if official:
        heading_steps = official_step_headings(history.both_observed(), motion)
    else:
        heading_steps = step_headings(history)

    origin = history.origin
    heading = history.at_last(heading_steps)
    current_valid = history.current_valid

    future = FutureTargets.of(scenario, history, future_steps)
    y_valid = future.valid & current_valid[:, None]
    y = future.in_agent_frames(origin, heading, y_valid)

    lanes = lane_tokens(scenario, positions[valid], map_radius, num_hops, official_crop=official)
    return HPNetSample(
        scenario_id=scenario.scenario_id,
        track_id=history.track_id,
        positions=torch.from_numpy(positions.astype(np.float32)),
        valid=torch.from_numpy(valid),
        motion_length=torch.from_numpy(np.hypot(motion[..., 0], motion[..., 1]).astype(np.float32)),
        step_heading=torch.from_numpy(heading_steps.astype(np.float32)),
        origin=torch.from_numpy(origin.astype(np.float32)),
        heading=torch.from_numpy(heading.astype(np.float32)),
        current_valid=torch.from_numpy(current_valid),
        future=torch.from_numpy(future.positions.astype(np.float32)),
        future_valid=torch.from_numpy(future.valid),
        y=torch.from_numpy(y),
        y_valid=torch.from_numpy(y_valid),
        **{name: torch.from_numpy(value) for name, value in lanes.items()},
    )


def collate(samples: Sequence[HPNetSample]) -> HPNetBatch:
    """Concatenate samples (same H and F) into one flat batch, lane indices shifted per scene."""
    return HPNetBatch.collate(samples)
