"""One Lyft scene (a zarr's scene row and the frames, agents and light faces it indexes) -> schema v1 Scenario.

Steps: frame k of the scene is step k (l5kit indexes frames, not times; the frames are 0.1 s apart, a scene whose
median interval is off by more than 10% is skipped, the largest interval kept in `source_attributes`). The cut
(`--cut`): `benchmark` is the prediction challenge's test layout, the scene's first 100 frames observed (current
step 99) and the next 50 predicted, 150 steps (fewer where the scene ends sooner: the challenge's test zarr holds
the 100 observed frames only); `scene` keeps every frame (248 in the release) with the same current step, for
pre-training (window pairs anywhere in 25 s). A scene of fewer than 100 frames is skipped.

Agents: the ego from the frame poses (`ego_translation` x, y; heading the yaw of `ego_rotation`; velocity the
backward difference of its positions over the frames' timestamps, so none at step 0; size l5kit's Ford Fusion box,
4.87 x 1.85 x 1.8 m), then every track of the agent rows (agents.py: which rows are agents, their types) in order
of first appearance, position = centroid, heading = yaw, velocity and size (extent) as the zarr gives them. Track
ids are the zarr's per-scene ids. Position z is ABSENT (the agents have none; the ego's z is kept only as the
origin's). Category SCORED for the agents the challenge scored at the current step (agents.py), else UNSCORED;
no focal agent. Origin: the ego at the current step (x, y, z). Map: map_crop.py; signals: signals.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from smartpretrain.convert.assemble import NativeTracks, assemble_scenario, wrap_angle
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario, longer_than_horizon
from smartpretrain.convert.gc_pause import gc_paused
from smartpretrain.convert.lyft import agents as lyft_agents
from smartpretrain.convert.lyft.map_cache import load_map
from smartpretrain.convert.lyft.map_crop import crop_map
from smartpretrain.convert.lyft.semantic_map import MapFormatError
from smartpretrain.convert.lyft.signals import ACTIVE, read_signals
from smartpretrain.convert.lyft.zarr_source import SceneRows, parse_item, read_scene
from smartpretrain.convert.tracks import TrackStats, select_tracks
from smartpretrain.schema import FieldSource, Scenario, TrackCategory

DATASET = "lyft"
SOURCE_VERSION = "lyft-level5-prediction-zarr"
NATIVE_DT_S = 0.1
DT_TOLERANCE = 0.1  # relative, on the median frame interval
HISTORY_FRAMES = 100  # the challenge's test scenes: 100 frames observed ...
FUTURE_FRAMES = 50  # ... and 50 predicted (5 s)
CUTS = ("benchmark", "scene")
DEFAULT_CUT = "benchmark"
DEFAULT_MAP_RADIUS_M = 100.0
EGO_TRACK_ID = "ego"
EGO_SIZE_M = (4.87, 1.85, 1.8)  # l5kit's ego box (rasterization/rasterizer.py: EGO_EXTENT_*)


def ego_yaw(rotation: np.ndarray) -> np.ndarray:
    """Yaw [F] of rotation matrices [F,3,3] (the z angle of a static x-y-z Euler decomposition, l5kit's
    `rotation33_as_yaw`)."""
    return np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])


def read_scenario(item: str | Path, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    """Convert the scene named by `item` (`<zarr>#<scene index>`, zarr_source.py)."""
    with gc_paused():
        zarr_path, index = parse_item(str(item))
        return scenario_from_rows(read_scene(zarr_path, index), zarr_path, index, split, config)


def _steps(rows: SceneRows, where: str, config: ConvertConfig) -> tuple[int, float]:
    """(native steps of the cut, the largest frame interval in s), once the frames say 10 Hz and the cut fits."""
    cut = str(config.option("cut") or DEFAULT_CUT)
    if cut not in CUTS:
        raise SkipScenario("unknown cut", f"--cut {cut!r}: expected one of {', '.join(CUTS)}")
    available = len(rows.frames)
    if available < HISTORY_FRAMES:
        raise SkipScenario("scene shorter than the history", f"{where}: {available} frames, the cut needs "
                           f"{HISTORY_FRAMES} observed")
    num_steps = min(available, HISTORY_FRAMES + FUTURE_FRAMES) if cut == "benchmark" else available
    stamps = rows.frames["timestamp"][:num_steps].astype(np.int64)
    intervals = np.diff(stamps) / 1e9
    if (intervals <= 0).any():
        raise SkipScenario("timestamps not increasing", f"{where}: frame {int(np.argmin(intervals)) + 1}")
    median = float(np.median(intervals))
    if abs(median - NATIVE_DT_S) > DT_TOLERANCE * NATIVE_DT_S:
        raise SkipScenario("timestamps not 10 Hz", f"{where}: median frame interval {median:.4f} s")
    if num_steps > config.horizon:
        raise longer_than_horizon(where, num_steps, config.horizon)
    return num_steps, float(intervals.max())


def _ego(rows: SceneRows, num_steps: int, origin: np.ndarray) -> dict[str, np.ndarray]:
    """The ego's [1, N] arrays: positions and headings of every frame, velocity from the past frames only."""
    frames = rows.frames[:num_steps]
    xy = frames["ego_translation"][:, :2].astype(np.float64)
    t = frames["timestamp"].astype(np.int64) / 1e9
    velocity = np.zeros((num_steps, 2))
    velocity[1:] = np.diff(xy, axis=0) / np.diff(t)[:, None]
    velocity_valid = np.ones(num_steps, dtype=bool)
    velocity_valid[0] = False
    return {"position": (xy - origin[:2])[None], "heading": wrap_angle(ego_yaw(frames["ego_rotation"]))[None],
            "velocity": velocity[None], "size": np.broadcast_to(np.array(EGO_SIZE_M), (1, num_steps, 3)),
            "velocity_valid": velocity_valid[None]}


def _row_frames(rows: SceneRows) -> np.ndarray:
    """Each agent row's frame index within the scene."""
    starts = rows.frames["agent_index_interval"][:, 0] - rows.agent_start
    counts = np.diff(np.append(starts, len(rows.agents)))
    return np.repeat(np.arange(len(rows.frames)), counts)


def _tracks(rows: SceneRows, where: str, num_steps: int, origin: np.ndarray, current: int
            ) -> tuple[dict[str, np.ndarray], list[str], set[int], int]:
    """Dense [A, N] arrays of the agent tracks, their ids, the scored ids, and the rows that are no agents."""
    agents = rows.agents
    frame = _row_frames(rows)
    agent_labels, types = lyft_agents.label_table(rows.labels, agents["label_probabilities"].shape[1], where)
    is_agent = lyft_agents.is_agent(agents["label_probabilities"], agent_labels)
    mask = lyft_agents.availability(frame, agents["track_id"], agents["centroid"], agents["yaw"], agents["extent"],
                                    is_agent, rows.frames["ego_translation"][:, :2])
    scored = lyft_agents.scored_tracks(mask, frame, agents["track_id"], current)
    keep = is_agent & (frame < num_steps)
    for name in ("centroid", "extent", "yaw", "velocity"):
        if not np.isfinite(agents[name][keep]).all():
            raise SkipScenario("non-finite values", f"{where}: agent {name}")
    kept = agents[keep]
    step = frame[keep]
    ids, first, row_track = np.unique(kept["track_id"], return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # tracks in order of first appearance
    rank = np.empty(len(ids), dtype=np.int64)
    rank[order] = np.arange(len(ids))
    row_track = rank[row_track.ravel()]
    ids = ids[order]
    valid = np.zeros((len(ids), num_steps), dtype=bool)
    valid[row_track, step] = True
    if int(valid.sum()) != len(kept):
        raise SkipScenario("duplicate states", f"{where}: a track has two agent rows in one frame")
    dense = {"position": np.zeros((len(ids), num_steps, 2)), "heading": np.zeros((len(ids), num_steps)),
             "velocity": np.zeros((len(ids), num_steps, 2)), "size": np.zeros((len(ids), num_steps, 3))}
    dense["position"][row_track, step] = kept["centroid"] - origin[:2]
    dense["heading"][row_track, step] = wrap_angle(kept["yaw"])
    dense["velocity"][row_track, step] = kept["velocity"]
    dense["size"][row_track, step] = kept["extent"]
    dense["valid"] = valid
    dense["agent_type"] = lyft_agents.track_types(kept["label_probabilities"], row_track, len(ids), agent_labels,
                                                  types, step <= current)
    return dense, [str(int(i)) for i in ids.tolist()], scored, int((~is_agent).sum())


def _load_map(config: ConvertConfig, where: str):
    map_path, meta = config.option("map_path"), config.option("meta_path")
    if not map_path:
        raise SkipScenario("no semantic map", f"{where}: no --map given")
    try:
        return load_map(Path(str(map_path)), Path(str(meta)) if meta else None)
    except FileNotFoundError as exc:
        raise SkipScenario("missing semantic map", f"{where}: {exc.filename or map_path} does not exist") from exc
    except OSError as exc:
        raise SkipScenario("unreadable semantic map", f"{where}: {map_path}: {exc}") from exc
    except MapFormatError as exc:
        raise SkipScenario("malformed semantic map", str(exc)) from exc


def scenario_from_rows(rows: SceneRows, zarr_path: Path, index: int, split: str, config: ConvertConfig
                       ) -> tuple[Scenario, TrackStats]:
    """The conversion proper, from one scene's rows (the reader above adds the zarr reading)."""
    where = f"{zarr_path} scene {index}"
    num_steps, max_interval = _steps(rows, where, config)
    lyft_map = _load_map(config, where)
    current = HISTORY_FRAMES - 1
    ego_translation = rows.frames["ego_translation"]
    if not np.isfinite(ego_translation[:num_steps]).all() or not np.isfinite(rows.frames["ego_rotation"]).all():
        raise SkipScenario("non-finite values", f"{where}: ego pose")
    origin = ego_translation[current].astype(np.float64).copy()
    ego = _ego(rows, num_steps, origin)
    dense, track_ids, scored, not_agents = _tracks(rows, where, num_steps, origin, current)
    category = np.array([TrackCategory.SCORED if int(t) in scored else TrackCategory.UNSCORED for t in track_ids],
                        dtype=np.uint8)
    is_ego = np.zeros(len(track_ids) + 1, dtype=bool)
    is_ego[0] = True
    valid = np.concatenate([np.ones((1, num_steps), dtype=bool), dense["valid"]])
    keep, stats = select_tracks(valid, is_ego | np.concatenate([[False], category == TrackCategory.SCORED]),
                                config.track_filter)
    velocity_valid = np.concatenate([ego["velocity_valid"], dense["valid"]])
    tracks = NativeTracks(
        track_id=[tid for tid, k in zip([EGO_TRACK_ID, *track_ids], keep.tolist()) if k],
        agent_type=np.concatenate([[1], dense["agent_type"]])[keep],
        category=np.concatenate([[TrackCategory.UNSCORED], category])[keep], is_ego=is_ego[keep], valid=valid[keep],
        **{name: np.concatenate([ego[name], dense[name]])[keep] for name in ("position", "heading", "velocity",
                                                                             "size")},
        velocity_valid=velocity_valid[keep])

    observed = valid[:, :current + 1]  # the map is cropped around the past and present of every agent
    positions = np.concatenate([ego["position"], dense["position"]])[:, :current + 1][observed] + origin[:2]
    radius = float(config.option("map_radius_m") or DEFAULT_MAP_RADIUS_M)
    map_arrays, centerline_of = crop_map(lyft_map, positions, radius, origin, config)
    face_rows = _face_rows(rows, num_steps)
    signal_lane, signal_stop, signal_state, without_lane = read_signals(
        lyft_map, centerline_of, *face_rows, num_steps, config.horizon, origin)

    attributes = {"zarr": zarr_path.name, "scene_index": str(index), "host": str(rows.scene["host"]),
                  "ego_velocity": "derived", "rows_not_agents": str(not_agents),
                  "frame_interval_max_s": f"{max_interval:.4f}", "map_lanes": str(len(centerline_of))}
    if without_lane:
        attributes["signals_without_lane"] = str(without_lane)
    scenario = assemble_scenario(
        config, tracks, map_arrays, dataset=DATASET, source_version=SOURCE_VERSION, split=split,
        scenario_id=f"{zarr_path.name.removesuffix('.zarr')}-{index:06d}", dt=NATIVE_DT_S, current_step=current,
        origin=origin, field_sources={"position_z": FieldSource.ABSENT, "heading": FieldSource.SOURCE,
                                      "velocity": FieldSource.SOURCE, "size": FieldSource.SOURCE},
        map_id=lyft_map.path.stem, start_timestamp_ns=int(rows.frames["timestamp"][0]),
        source_attributes=attributes, signal_lane=signal_lane, signal_stop_point=signal_stop,
        signal_state=signal_state)
    return scenario, stats


def _face_rows(rows: SceneRows, num_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(face id, active, step) of the light-face rows of the scenario's steps."""
    starts = rows.frames["traffic_light_faces_index_interval"][:, 0] - rows.face_start
    counts = np.diff(np.append(starts, len(rows.faces)))
    step = np.repeat(np.arange(len(rows.frames)), counts)
    inside = step < num_steps
    faces = rows.faces[inside]
    return faces["face_id"], faces["traffic_light_face_status"][:, ACTIVE] > 0, step[inside]
