"""Forecast-MAE's inputs from a Scenario: the whole scene in the focal agent's frame at the current step.

Decisions (the official extractor is for AV2 only; these keep its meaning on every dataset and window):
- History and agents: agent_history.py (the H steps ending at the current step; agents observed at least once in
  them, in source row order), kept if their last observed history position lies within `radius` of the frame
  origin (the official 150 m around the focal agent); the frame agent is always kept. The official extractor also
  drops agents more than 5 m from every lane; only under parity=official here (below). Labels: future_targets.py.
- Frame agent ("focal"), chosen from steps <= current_step only: the schema's focal track if it is observed at the
  current step (AV2 and AV1 downstream samples, and any window where it is observed at its last step); else the ego
  if observed at the current step (WOMD has no focal track); else the agent observed at the current step with the
  most observed history steps (first row on ties); else, nobody being observed at the current step, the agent
  observed latest. Frame = its position at its last observed history step and its heading there: the schema
  heading where `heading_valid`, else the direction of its latest displacement of at least 1 mm, else 0.
- Per agent, in the focal frame: `x` = position differences p[t] - p[t-1] (zero unless both steps are observed;
  step 0 zero), `speed_diff` = the same difference of the speed |v| (also zero where the velocity is not valid),
  `valid`; `center` = the last observed history position, `angle` = the heading there relative to the frame
  (0 where the heading is not valid), `positions` = the history positions (the MAE's history target is
  positions - center).
- Labels (`label_fields`): the steps after the current one up to F, each agent's positions minus its own
  center, rotated into the focal frame — i.e. in the frame (origin = the agent's current position, heading = the
  focal heading) that `agent_index` names, the frame of the Prediction. Valid only where observed and the agent
  is observed at the current step. `future_ok` (also a label field: it says whether the future exists) adds the
  official exclusion of static and unknown object types (STATIC, BACKGROUND, CONSTRUCTION, RIDERLESS_BICYCLE, and
  UNKNOWN where the dataset gives types: AV1 types every track UNKNOWN); the focal agent is never excluded.
- Agent types: the official four classes — vehicle (VEHICLE, BUS), pedestrian, two-wheeler (MOTORCYCLIST,
  CYCLIST), other.
- Lanes (lanes.py): centreline pieces of `lane_points` points in the focal frame; points outside the square of
  half-side `radius` around the origin are padding (zeroed, as the official code) and pieces with no point left
  are dropped; `lane_center` = the mean of the two middle points, `lane_angle` = the direction between them.

`parity="official"` (model.py) applies the official extractor's rules (Av2Extractor.process), each reading steps
<= the current step only, so as causal as the above: only agents observed at the current step (and the frame
agent) are kept; after the lanes, the agents whose current position is 5 m or more from every lane point (the
padded points' zeros included, as the official) are dropped; the focal agent comes first, the others in source row
order; the agents of the types the official does not train lose their future (a label); lanes are
`lanes.official_lanes` (one token per lane, boundaries' midpoint line, av2's preselection).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from smartpretrain.schema import AgentType, FieldSource, Scenario
from smartpretrain.train.backbones.agent_history import AgentHistory
from smartpretrain.train.backbones.forecast_mae.lanes import lane_pieces, official_lanes
from smartpretrain.train.backbones.future_targets import FutureTargets
from smartpretrain.train.backbones.scene_batch import SceneBatch, SceneSample
from smartpretrain.train.backbones.tensor_fields import TensorFields
from smartpretrain.train.frames import to_agent_frame

LABEL_FIELDS = ("y", "y_valid", "future_ok")
MIN_FRAME_DISPLACEMENT_M = 1e-3
OFFICIAL_LANE_DISTANCE_M = 5.0  # parity=official: agents farther than this from every lane point are dropped
NUM_AGENT_CLASSES = 4
_CLASS = np.full(max(AgentType) + 1, 3, dtype=np.int64)  # AgentType → the official class; others: 3
_CLASS[[AgentType.VEHICLE, AgentType.BUS]] = 0
_CLASS[AgentType.PEDESTRIAN] = 1
_CLASS[[AgentType.MOTORCYCLIST, AgentType.CYCLIST]] = 2
_STATIC_TYPES = (AgentType.STATIC, AgentType.BACKGROUND, AgentType.CONSTRUCTION, AgentType.RIDERLESS_BICYCLE)


@dataclass(eq=False)
class ForecastMAETensors(TensorFields):
    """N agents, H history steps, F future steps, M lane pieces of P points; coordinates in the focal frame."""

    track_id: list[str]  # [N]
    x: torch.Tensor  # float32 [N, H, 2] position differences
    speed_diff: torch.Tensor  # float32 [N, H]
    valid: torch.Tensor  # bool [N, H]
    positions: torch.Tensor  # float32 [N, H, 2], zero where unobserved
    center: torch.Tensor  # float32 [N, 2] last observed history position
    angle: torch.Tensor  # float32 [N] heading there, relative to the frame
    agent_type: torch.Tensor  # int64 [N] in 0..3
    focal: torch.Tensor  # bool [N] the frame agent (one per scene)
    origin: torch.Tensor  # float32 [N, 2] the center in the scene frame (the Prediction frame's origin)
    frame_heading: torch.Tensor  # float32 [N] the focal heading in the scene frame (same for a scene's agents)
    current_valid: torch.Tensor  # bool [N]
    y: torch.Tensor  # float32 [N, F, 2] future minus center, focal frame
    y_valid: torch.Tensor  # bool [N, F]
    future_ok: torch.Tensor  # bool [N] has a valid future of a trainable type
    lane_points: torch.Tensor  # float32 [M, P, 2], zero at padding
    lane_point_valid: torch.Tensor  # bool [M, P]
    lane_center: torch.Tensor  # float32 [M, 2]
    lane_angle: torch.Tensor  # float32 [M]


@dataclass(eq=False)
class ForecastMAESample(ForecastMAETensors, SceneSample):
    """One featurized scene (CPU tensors)."""


@dataclass(eq=False)
class ForecastMAEBatch(ForecastMAETensors, SceneBatch):
    """Samples concatenated: agents and lanes flat, with the scene of each row."""

    lane_batch: torch.Tensor  # int64 [M]

    scene_of_rows: ClassVar[dict[str, str]] = {"agent_batch": "track_id", "lane_batch": "lane_points"}


def choose_focal(scenario: Scenario, rows: np.ndarray, valid: np.ndarray) -> int:
    """Index into `rows` of the frame agent (module doc), from the history validity `valid` [n, H] only."""
    now = valid[:, -1]
    for flag in (scenario.is_focal[rows], scenario.is_ego[rows]):
        hit = np.flatnonzero(flag & now)
        if hit.size:
            return int(hit[0])
    seen = valid.sum(axis=1)
    if now.any():
        return int(np.flatnonzero(now)[np.argmax(seen[now])])
    h = valid.shape[1]
    last = np.where(valid.any(axis=1), h - 1 - np.argmax(valid[:, ::-1], axis=1), -1)
    latest = np.flatnonzero(last == last.max())
    return int(latest[np.argmax(seen[latest])])


def _frame_heading(history: AgentHistory, focal: int) -> float:
    """The frame agent's heading at its last observed step (module doc)."""
    observed = np.flatnonzero(history.valid[focal])
    last = observed[-1]
    if history.heading_valid[focal, last]:
        return float(history.headings[focal, last])
    xy = history.positions[focal]
    for later, earlier in zip(observed[::-1][:-1], observed[::-1][1:]):
        d = xy[later] - xy[earlier]
        if np.hypot(d[0], d[1]) >= MIN_FRAME_DISPLACEMENT_M:
            return float(np.arctan2(d[1], d[0]))
    return 0.0


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _lanes(scenario: Scenario, origin: np.ndarray, heading: float, radius: float, lane_points: int,
           lane_piece_m: float, official: bool) -> dict[str, np.ndarray]:
    """Lane tokens in the focal frame (module doc): points (zero at padding), their validity, centre, angle."""
    if official:
        pieces = official_lanes(scenario, origin, radius, lane_points)
    else:
        pieces = lane_pieces(scenario, lane_points, lane_piece_m)
    m = pieces.shape[0]
    local = to_agent_frame(pieces, np.broadcast_to(origin, (m, 2)), np.full(m, heading), np.float64)
    point_valid = (np.abs(local) <= radius).all(axis=-1)
    kept = point_valid.any(axis=1)
    local, point_valid = local[kept], point_valid[kept]
    mid = lane_points // 2
    lane_center = (local[:, mid - 1] + local[:, mid]) / 2
    delta = local[:, mid] - local[:, mid - 1]
    lane_angle = np.arctan2(delta[:, 1], delta[:, 0])
    local[~point_valid] = 0.0
    return {"points": local, "valid": point_valid, "center": lane_center, "angle": lane_angle}


def near_lanes(centres: np.ndarray, lane_points: np.ndarray) -> np.ndarray:
    """parity=official: bool [n], agents whose current position `centres` [n, 2] (focal frame) lies within
    `OFFICIAL_LANE_DISTANCE_M` of a lane point; every point of the lanes [M, P, 2] counts, the zeros of padded
    points too, as in the official extractor (so the surroundings of the focal agent's position count whenever a
    lane reaches beyond the crop). Without any lane nobody is filtered."""
    samples = lane_points.reshape(-1, 2)
    if samples.shape[0] == 0:
        return np.ones(centres.shape[0], dtype=bool)
    nearest = np.full(centres.shape[0], np.inf)
    for chunk in range(0, samples.shape[0], 4096):
        d = centres[:, None, :] - samples[None, chunk:chunk + 4096]
        nearest = np.minimum(nearest, np.hypot(d[..., 0], d[..., 1]).min(axis=1))
    return nearest < OFFICIAL_LANE_DISTANCE_M


def _frame_agents(scenario: Scenario, history: AgentHistory, radius: float,
                  official: bool) -> tuple[AgentHistory, int, float]:
    """(kept agents, index of the frame agent among them, frame heading): agents observed in the history
    (official: at the current step) within `radius` of the frame origin, and the frame agent."""
    if history.num_agents == 0:
        raise ValueError(f"{scenario.scenario_id}: no agent is observed in the history")
    focal = choose_focal(scenario, history.rows, history.valid)
    frame_heading = _frame_heading(history, focal)
    centre_scene = history.origin
    keep = np.hypot(*(centre_scene - centre_scene[focal]).T) <= radius
    if official:
        keep &= history.valid[:, -1]
    keep[focal] = True
    return history.take(np.flatnonzero(keep)), int(np.cumsum(keep)[focal] - 1), frame_heading


def featurize(scenario: Scenario, history_steps: int, future_steps: int, radius: float, lane_points: int,
              lane_piece_m: float, parity: str = "project") -> ForecastMAESample:
    """One scenario (window or downstream sample) → ForecastMAESample (module doc for every decision, `parity`
    too)."""
    official = parity == "official"
    history, focal, frame_heading = _frame_agents(scenario, AgentHistory.of(scenario, history_steps), radius,
                                                  official)
    frame_origin = history.origin[focal]
    lanes = _lanes(scenario, frame_origin, frame_heading, radius, lane_points, lane_piece_m, official)
    if official:  # the 5 m agent-to-lane filter, then the focal agent first (the official order)
        n = history.num_agents
        centres = to_agent_frame(history.origin[:, None], np.broadcast_to(frame_origin, (n, 2)),
                                 np.full(n, frame_heading), np.float64)[:, 0]
        near = near_lanes(centres, lanes["points"])
        near[focal] = True
        others = np.flatnonzero(near)
        history = history.take(np.concatenate([[focal], others[others != focal]]))
        focal = 0
    return _sample(scenario, history, focal, frame_origin, frame_heading, future_steps, lanes, official)


def _trainable(scenario: Scenario, types: np.ndarray) -> np.ndarray:
    """bool [n]: agents of a type the official recipe trains (module doc)."""
    trainable = ~np.isin(types, _STATIC_TYPES)
    if scenario.field_sources.get("agent_type", FieldSource.SOURCE) == FieldSource.SOURCE and \
            not (types == AgentType.UNKNOWN).all():
        trainable &= types != AgentType.UNKNOWN
    return trainable


def _sample(scenario: Scenario, history: AgentHistory, focal: int, frame_origin: np.ndarray, frame_heading: float,
            future_steps: int, lanes: dict[str, np.ndarray], official: bool) -> ForecastMAESample:
    """The kept agents' features and labels in the focal frame (module doc)."""
    valid = history.valid
    n, history_steps = valid.shape
    centre_scene = history.origin
    headings = np.full(n, frame_heading)
    positions = to_agent_frame(history.positions, np.broadcast_to(frame_origin, (n, 2)), headings, np.float64)
    positions[~valid] = 0.0
    disp = np.zeros_like(positions)
    disp[:, 1:] = np.where(history.both_observed()[:, 1:, None], positions[:, 1:] - positions[:, :-1], 0.0)
    speed = np.hypot(*history.velocities.transpose(2, 0, 1)).astype(np.float64)
    speed_ok = history.velocity_valid & valid
    speed_diff = np.zeros((n, history_steps))
    speed_diff[:, 1:] = np.where(speed_ok[:, 1:] & speed_ok[:, :-1], speed[:, 1:] - speed[:, :-1], 0.0)
    angle = np.where(history.at_last(history.heading_valid),
                     _wrap(history.at_last(history.headings) - frame_heading), 0.0)
    current_valid = history.current_valid

    future = FutureTargets.of(scenario, history, future_steps)
    y_valid = future.valid & current_valid[:, None]
    trainable = _trainable(scenario, history.agent_type)
    is_focal = np.zeros(n, dtype=bool)
    is_focal[focal] = True
    if official:  # the official extractor removes the future of the types it does not train
        y_valid &= (trainable | is_focal)[:, None]
    y = future.in_agent_frames(centre_scene, headings, y_valid)
    future_ok = y_valid.any(axis=1) & (trainable | is_focal)
    agent_class = _CLASS[np.clip(history.agent_type.astype(np.int64), 0, _CLASS.size - 1)]

    def f32(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    return ForecastMAESample(
        scenario_id=scenario.scenario_id,
        track_id=history.track_id,
        x=f32(disp), speed_diff=f32(speed_diff), valid=torch.from_numpy(valid.copy()), positions=f32(positions),
        center=f32(history.at_last(positions)), angle=f32(angle), agent_type=torch.from_numpy(agent_class),
        focal=torch.from_numpy(is_focal), origin=f32(centre_scene), frame_heading=f32(headings),
        current_valid=torch.from_numpy(current_valid), y=f32(y), y_valid=torch.from_numpy(y_valid),
        future_ok=torch.from_numpy(future_ok), lane_points=f32(lanes["points"]),
        lane_point_valid=torch.from_numpy(lanes["valid"].copy()), lane_center=f32(lanes["center"]),
        lane_angle=f32(lanes["angle"]),
    )


def collate(samples: Sequence[ForecastMAESample]) -> ForecastMAEBatch:
    """Concatenate samples (same H, F and P) into one flat batch."""
    return ForecastMAEBatch.collate(samples)
