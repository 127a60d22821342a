"""Which detections are agents, of which type, and which agents the Lyft prediction challenge scored.

Agents (l5kit `filter_agents_by_labels`, threshold 0.5): a row is an agent when its probabilities of the agent
labels (car, van, tram, bus, truck, emergency and other vehicle, bicycle, motorcycle, cyclist, motorcyclist,
pedestrian, animal) sum to more than 0.5; the other rows (PERCEPTION_LABEL_NOT_SET / UNKNOWN / DONTCARE, the
larger part of a real scene) are no agents in any l5kit dataset and are left out, counted. A track's type: its
most probable agent label over its kept rows up to the current step (summed; over its later rows for a track first
seen after it), as `LABEL_TYPES` maps it; Lyft labels a
two-wheeler and its rider apart, and a tracked two-wheeler moves with its rider, so both map to the rider's type.
The labels come from the zarr's `.zattrs`, by name: a label this table does not know skips the scene.

Scored agents (the challenge's test set, l5kit `create_chopped_dataset` with `select_agents`): at the current
frame, the agents whose availability mask (th_agent_prob 0.5, yaw 30 degrees, extent ratio 1.1, distance to the
ego 50 m) counts at least 10 future frames. The mask, per track in frame order: a row fails alone when it is no
agent or lies 50 m or more from the ego (its mask is 0, 0 and it ends the track's run); a row ends the run before
it and starts a new one when it does not follow the run's last row on the next frame, its yaw turned by 30 degrees
or more, or its footprint area changed by a factor of 1.1 or more (or either is below 1 cm^2); each row of a run
gets (rows before it, rows after it) in that run.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.schema import AgentType

LABEL_THRESHOLD = 0.5
MIN_FUTURE_FRAMES = 10
TH_YAW_DEGREES = 30.0
TH_EXTENT_RATIO = 1.1
TH_DISTANCE_EGO_M = 50.0

# label -> type for agent labels; None for the labels that are no agents
LABEL_TYPES: dict[str, AgentType | None] = {
    "PERCEPTION_LABEL_NOT_SET": None, "PERCEPTION_LABEL_UNKNOWN": None, "PERCEPTION_LABEL_DONTCARE": None,
    "AVRESEARCH_LABEL_DONTCARE": None,
    "PERCEPTION_LABEL_CAR": AgentType.VEHICLE, "PERCEPTION_LABEL_VAN": AgentType.VEHICLE,
    "PERCEPTION_LABEL_TRAM": AgentType.BUS, "PERCEPTION_LABEL_BUS": AgentType.BUS,
    "PERCEPTION_LABEL_TRUCK": AgentType.VEHICLE, "PERCEPTION_LABEL_EMERGENCY_VEHICLE": AgentType.VEHICLE,
    "PERCEPTION_LABEL_OTHER_VEHICLE": AgentType.VEHICLE, "PERCEPTION_LABEL_BICYCLE": AgentType.CYCLIST,
    "PERCEPTION_LABEL_MOTORCYCLE": AgentType.MOTORCYCLIST, "PERCEPTION_LABEL_CYCLIST": AgentType.CYCLIST,
    "PERCEPTION_LABEL_MOTORCYCLIST": AgentType.MOTORCYCLIST, "PERCEPTION_LABEL_PEDESTRIAN": AgentType.PEDESTRIAN,
    "PERCEPTION_LABEL_ANIMAL": AgentType.OTHER,
}


def label_table(labels: list[str], width: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(bool [K]: which label columns are agent labels, uint8 [K]: their AgentType) for the zarr's labels."""
    if len(labels) != width:
        raise SkipScenario("label list mismatch", f"{where}: .zattrs lists {len(labels)} labels, "
                           f"label_probabilities has {width}")
    unknown = [name for name in labels if name not in LABEL_TYPES]
    if unknown:
        raise SkipScenario("unknown perception label", f"{where}: {', '.join(unknown)}")
    types = [LABEL_TYPES[name] for name in labels]
    return (np.array([t is not None for t in types], dtype=bool),
            np.array([AgentType.UNKNOWN if t is None else t for t in types], dtype=np.uint8))


def is_agent(probabilities: np.ndarray, agent_labels: np.ndarray) -> np.ndarray:
    """Bool per row: the agent labels' probabilities sum to more than the threshold."""
    return probabilities[:, agent_labels].sum(axis=1) > LABEL_THRESHOLD


def track_types(probabilities: np.ndarray, row_track: np.ndarray, num_tracks: int, agent_labels: np.ndarray,
                types: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """AgentType per track: its most probable agent label over its rows' summed probabilities, counting only its
    `observed` rows (up to the current step) where it has any, so the type of a track seen in the history does not
    depend on the future."""
    summed = np.zeros((num_tracks, probabilities.shape[1]))
    np.add.at(summed, row_track[observed], probabilities[observed].astype(np.float64))
    later = np.zeros_like(summed)
    np.add.at(later, row_track[~observed], probabilities[~observed].astype(np.float64))
    summed = np.where(summed.sum(axis=1, keepdims=True) > 0, summed, later)
    summed[:, ~agent_labels] = -1.0
    return types[np.argmax(summed, axis=1)]


def _angle_diff_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi) * 180.0 / np.pi


def availability(frame: np.ndarray, track: np.ndarray, centroid: np.ndarray, yaw: np.ndarray, extent: np.ndarray,
                 agent: np.ndarray, ego_xy: np.ndarray) -> np.ndarray:
    """The availability mask [R, 2] (past, future frames) of every row of a scene (module doc); `frame` is each
    row's frame index in the scene, `ego_xy` [F, 2] the ego per frame."""
    rows = len(frame)
    mask = np.zeros((rows, 2), dtype=np.int64)
    if not rows:
        return mask
    order = np.lexsort((frame, track))
    f, t = frame[order], track[order]
    point_ok = agent[order] & (np.linalg.norm(centroid[order] - ego_xy[f], axis=1) < TH_DISTANCE_EGO_M)
    area = extent[order, 0].astype(np.float64) * extent[order, 1]
    prev_area = np.roll(area, 1)
    ratio = np.maximum(area, prev_area) / np.maximum(np.minimum(area, prev_area), 1e-12)
    follows = np.zeros(rows, dtype=bool)
    follows[1:] = (t[1:] == t[:-1]) & point_ok[:-1] & (f[1:] == f[:-1] + 1)
    yaw_sorted = yaw[order].astype(np.float64)
    follows[1:] &= _angle_diff_degrees(yaw_sorted[1:], yaw_sorted[:-1]) < TH_YAW_DEGREES
    follows[1:] &= (area[1:] >= 0.01) & (prev_area[1:] >= 0.01) & (ratio[1:] < TH_EXTENT_RATIO)
    follows &= point_ok
    starts = point_ok & ~follows
    run = np.cumsum(starts) - 1
    members = np.flatnonzero(point_ok)
    run_of = run[members]
    first = np.flatnonzero(starts)
    lengths = np.bincount(run_of, minlength=len(first))
    past = members - first[run_of]
    sorted_mask = np.zeros((rows, 2), dtype=np.int64)
    sorted_mask[members, 0] = past
    sorted_mask[members, 1] = lengths[run_of] - past - 1
    mask[order] = sorted_mask
    return mask


def scored_tracks(mask: np.ndarray, frame: np.ndarray, track: np.ndarray, current_frame: int) -> set[int]:
    """Track ids the challenge scores at `current_frame`: at least MIN_FUTURE_FRAMES available future frames."""
    at_current = (frame == current_frame) & (mask[:, 1] >= MIN_FUTURE_FRAMES)
    return set(track[at_current].tolist())
