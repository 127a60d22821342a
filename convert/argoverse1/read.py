"""Argoverse 1 forecasting sequence (`<seq>.csv`) + its city vector map -> schema v1 Scenario.

Steps. A sequence is 50 lidar sweeps nominally at 10 Hz (20 in `test_obs`); the step of a row is the rank of its
TIMESTAMP among the file's distinct timestamps, as every AV1 consumer indexes them. Rounding (t - t0) / 0.1 does
not work on the real files: their sweep intervals jitter (0.07-0.15 s) and a few logs drop frames (medians up to
0.28 s, one interval of 0.51 s in the real sample), so rounding merges two sweeps into one step in 2 of the 60 real
files and residuals reach 50 ms in a third of them. A file is skipped as "timestamps not 10 Hz" when the median
interval between its distinct timestamps lies outside [0.6, 5] x 0.1 s (e.g. a 20 Hz or a 1 Hz file, or
timestamps in other units); the measured median and largest intervals are kept in `source_attributes`.

Derived fields (`field_sources`: heading and velocity DERIVED; position z and size ABSENT) are causal: the value at
step k depends on steps <= k only, so a history cut at the current step (the test_obs layout) gets the same values
as the full file, and nothing about the future reaches a model through them:
- velocity [m/s] = the backward difference (p[k] - p[j]) / (t[k] - t[j]) to the track's previous observed step j
  (over a gap too, on the real timestamps); the first observed step of a track has none (`velocity_valid` False,
  velocity 0);
- heading = atan2(vy, vx) at the latest step <= k whose speed is >= 0.5 m/s; below that speed (parked cars,
  whose positions only jitter) the heading is held from that earlier moving step; before a track first moves that
  fast it has no heading (`heading_valid` False, heading 0).

Roles: OBJECT_TYPE AV -> is_ego, AGENT -> is_focal (category FOCAL), OTHERS -> category UNSCORED; type UNKNOWN.
Origin: the AGENT's position at the current step. Map: the city map's lanes whose bounding box lies within
`--map-radius` (the option `map_radius_m`) of any position of any track in the CSV up to the current step (so the
map depends neither on `--tracks` nor on the future: a train/val file and the same file cut to its observed steps
get the same map).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from smartpretrain.convert.argoverse1.city_map import DEFAULT_MAP_RADIUS_M, CityMap, MapFormatError
from smartpretrain.convert.argoverse1.map_cache import load_city_map
from smartpretrain.convert.assemble import NativeTracks, assemble_scenario
from smartpretrain.convert.bounds import check_positions
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario, longer_than_horizon
from smartpretrain.convert.gc_pause import gc_paused
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.convert.tracks import TrackStats, select_tracks
from smartpretrain.schema import AgentType, EdgeType, FieldSource, PolylineType, Scenario, TrackCategory

DATASET = "argoverse1"
SOURCE_VERSION = "argoverse-forecasting-v1.1"
NATIVE_DT_S = 0.1
OBSERVED_STEPS = 20
"""AV1 observes 20 sweeps (2 s) and predicts 30: the current step is 19 in train/val (50 steps) and test_obs (20)."""
DT_RANGE = (0.6 * NATIVE_DT_S, 5.0 * NATIVE_DT_S)  # accepted median sweep interval, seconds (see module doc)
HEADING_MIN_SPEED = 0.5  # m/s; below it a finite-difference heading is noise
_ROLES = ("AV", "AGENT", "OTHERS")


def derive_motion(xy: np.ndarray, valid: np.ndarray, t: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Causal velocity [A,N,2], heading [A,N] and where each is usable (bool [A,N] each) from positions [A,N,2]
    on the steps' timestamps t [N] (see module doc). Every output at step k reads steps <= k only.

    Unusable and padded steps come out zero.
    """
    num_agents, n = valid.shape
    steps = np.broadcast_to(np.arange(n), (num_agents, n))
    seen = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)  # latest observed step <= k, or -1
    previous = np.full((num_agents, n), -1)
    previous[:, 1:] = seen[:, :-1]  # latest observed step < k
    velocity_valid = valid & (previous >= 0)
    back = np.clip(previous, 0, None)
    rows = np.arange(num_agents)[:, None]
    elapsed = np.where(velocity_valid, t[None, :] - t[back], 1.0)
    velocity = np.where(velocity_valid[..., None], (xy - xy[rows, back]) / elapsed[..., None], 0.0)
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    moving = velocity_valid & (speed >= HEADING_MIN_SPEED)
    last_moving = np.maximum.accumulate(np.where(moving, steps, -1), axis=1)  # latest moving step <= k, or -1
    heading_valid = valid & (last_moving >= 0)
    source = np.clip(last_moving, 0, None)
    raw = np.arctan2(velocity[..., 1], velocity[..., 0])
    heading = np.where(heading_valid, np.take_along_axis(raw, source, axis=1), 0.0)
    return velocity, heading, velocity_valid, heading_valid


def crop_map(city: CityMap, positions_xy: np.ndarray, radius: float, origin: np.ndarray,
             config: ConvertConfig) -> tuple[dict[str, np.ndarray], int]:
    """The city's lanes near the positions as schema map arrays (+ the number of lanes kept).

    Links between kept lanes become edges; links to lanes the crop dropped, or that the city map lacks, become
    external edges that keep the target lane id.
    """
    kept = city.lanes_near(positions_xy, radius)
    builder = MapBuilder()
    if len(kept):
        starts, ends = city.offsets[kept], city.offsets[kept + 1]
        counts = ends - starts
        idx = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()))
        builder.extend(city.points[idx], counts, PolylineType.LANE_CENTERLINE, city.lane_ids[kept],
                       is_intersection=city.is_intersection[kept], turn_direction=city.turn_direction[kept],
                       has_traffic_control=city.has_traffic_control[kept])
        new_index = np.full(city.num_lanes, -1, dtype=np.int64)
        new_index[kept] = np.arange(len(kept))
        lo, hi = city.link_offsets[kept], city.link_offsets[kept + 1]
        n = hi - lo
        links = np.repeat(lo - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
        src = np.repeat(np.arange(len(kept)), n)
        target = city.link_target[links]
        dst = np.where(target >= 0, new_index[np.maximum(target, 0)], -1)
        relation = city.link_type[links]
        internal = dst >= 0
        for rel in EdgeType:
            sel = internal & (relation == rel)
            if sel.any():
                builder.link(src[sel], rel, dst[sel])
        for s, rel, target_id in zip(src[~internal].tolist(), relation[~internal].tolist(),
                                     city.link_target_id[links][~internal].tolist()):
            builder.link_external(s, EdgeType(rel), target_id)
    return builder.build(origin, config.map_spacing_m, config.map_tolerance_m), len(kept)


def read_scenario(item: str | Path, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    """Convert one sequence CSV; raises SkipScenario with a reason for anything unusable."""
    with gc_paused():
        return _read_scenario(Path(item), split, config)


def _read_scenario(path: Path, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    from smartpretrain.convert.argoverse1.csv_table import (
        read_csv_table,  # imports polars: only in the processes that read CSVs
    )

    frame = read_csv_table(path)
    ts, x, y = _checked_columns(path, frame)
    times, step, intervals = _steps(path, ts, config)
    num_native, current_step = len(times), OBSERVED_STEPS - 1
    codes = frame["TRACK_ID"].rank("dense").to_numpy().astype(np.int64) - 1  # tracks in id order
    track_ids = frame["TRACK_ID"].unique().sort().to_list()
    valid = _valid_steps(path, codes, step, len(track_ids), num_native)
    is_ego, is_focal = _roles(path, frame, codes, len(track_ids))
    focal = int(np.flatnonzero(is_focal)[0])
    if not valid[focal, current_step]:
        raise SkipScenario("AGENT not observed at the current step", f"{path}: step {current_step}")
    cities = frame["CITY_NAME"].unique().to_list()
    if len(cities) != 1:
        raise SkipScenario("several cities", f"{path}: {', '.join(sorted(map(str, cities)))}")
    city_name = str(cities[0])

    # Dense [A, N] positions in the city frame, then the kept tracks relative to the origin.
    xy = np.zeros((len(track_ids), num_native, 2))
    xy[codes, step, 0] = x
    xy[codes, step, 1] = y
    origin = np.array([xy[focal, current_step, 0], xy[focal, current_step, 1], 0.0])
    check_positions(xy - origin[:2], valid, track_ids, f"{path}: scenario {path.stem}")  # before the map crop
    city = _city_map(path, city_name, config)

    keep, stats = select_tracks(valid, is_ego | is_focal, config.track_filter)
    kxy, kvalid = xy[keep], valid[keep]
    velocity, heading, velocity_valid, heading_valid = derive_motion(kxy, kvalid, times)
    category = np.where(is_focal, TrackCategory.FOCAL, TrackCategory.UNSCORED)
    tracks = NativeTracks(track_id=[track_ids[i] for i in np.flatnonzero(keep)],
                          agent_type=np.full(int(keep.sum()), AgentType.UNKNOWN), category=category[keep],
                          is_ego=is_ego[keep], is_focal=is_focal[keep], valid=kvalid, position=kxy - origin[:2],
                          heading=heading, velocity=velocity, heading_valid=heading_valid,
                          velocity_valid=velocity_valid)

    option = config.option("map_radius_m")
    radius = DEFAULT_MAP_RADIUS_M if option is None else float(option)  # type: ignore[arg-type]
    observed = step <= current_step
    map_arrays, num_lanes = crop_map(city, np.stack([x[observed], y[observed]], axis=1), radius, origin, config)

    scenario = assemble_scenario(
        config, tracks, map_arrays, dataset=DATASET, source_version=SOURCE_VERSION, split=split,
        scenario_id=path.stem, dt=NATIVE_DT_S, current_step=current_step, origin=origin,
        field_sources={"position_z": FieldSource.ABSENT, "heading": FieldSource.DERIVED,
                       "velocity": FieldSource.DERIVED, "size": FieldSource.ABSENT},
        city=city_name, map_id=city.path.stem, start_timestamp_ns=int(round(float(times[0]) * 1e9)),
        source_attributes={"timestamp_interval_median_s": f"{float(np.median(intervals)):.4f}",
                           "timestamp_interval_max_s": f"{float(intervals.max()):.4f}",
                           "map_radius_m": f"{radius:g}", "map_lanes": str(num_lanes)},
    )
    return scenario, stats


def _checked_columns(path: Path, frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TIMESTAMP, X, Y as arrays, once every value is finite and no id, role or city is empty."""
    ts = frame["TIMESTAMP"].to_numpy()
    x = frame["X"].to_numpy()
    y = frame["Y"].to_numpy()
    finite = np.isfinite(ts) & np.isfinite(x) & np.isfinite(y)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise SkipScenario("non-finite values", f"{path}: data row {row + 1} (and {int((~finite).sum()) - 1} more)")
    if frame["TRACK_ID"].null_count() or frame["OBJECT_TYPE"].null_count() or frame["CITY_NAME"].null_count():
        raise SkipScenario("csv missing values", f"{path}: empty TRACK_ID, OBJECT_TYPE or CITY_NAME")
    return ts, x, y


def _steps(path: Path, ts: np.ndarray, config: ConvertConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the distinct timestamps, each row's step = its timestamp's rank, the intervals), checked (module doc)."""
    times, step = np.unique(ts, return_inverse=True)
    num_native = len(times)
    if num_native < OBSERVED_STEPS:
        raise SkipScenario("too few timestamps", f"{path}: {num_native} distinct timestamps, need "
                           f">= {OBSERVED_STEPS} observed steps")
    intervals = np.diff(times)
    median_dt = float(np.median(intervals))
    if not DT_RANGE[0] <= median_dt <= DT_RANGE[1]:
        raise SkipScenario("timestamps not 10 Hz", f"{path}: median interval {median_dt:.4f} s between "
                           f"{num_native} distinct timestamps, expected ~{NATIVE_DT_S} s")
    if num_native > config.horizon:
        raise longer_than_horizon(str(path), num_native, config.horizon)
    return times, step, intervals


def _valid_steps(path: Path, codes: np.ndarray, step: np.ndarray, num_tracks: int, num_native: int) -> np.ndarray:
    """[A, N] bool: where each track has a row; two rows of one track at one timestamp are refused."""
    flat = codes * num_native + step
    valid = np.zeros(num_tracks * num_native, dtype=bool)
    valid[flat] = True
    if int(valid.sum()) != len(flat):
        raise SkipScenario("duplicate states", f"{path}: a track has two rows with one TIMESTAMP")
    return valid.reshape(num_tracks, num_native)


def _roles(path: Path, frame, codes: np.ndarray, num_tracks: int) -> tuple[np.ndarray, np.ndarray]:
    """(is_ego, is_focal) per track from its first row's OBJECT_TYPE: one AGENT, at most one AV."""
    first_row = np.full(num_tracks, len(codes), dtype=np.int64)
    np.minimum.at(first_row, codes, np.arange(len(codes)))
    roles = frame["OBJECT_TYPE"].gather(first_row).to_list()
    unknown = sorted(set(roles) - set(_ROLES))
    if unknown:
        raise SkipScenario("unknown object_type", f"{path}: {', '.join(map(str, unknown))}")
    is_ego = np.array([r == "AV" for r in roles])
    is_focal = np.array([r == "AGENT" for r in roles])
    if not is_focal.any():
        raise SkipScenario("no AGENT track", str(path))
    if is_focal.sum() > 1 or is_ego.sum() > 1:
        raise SkipScenario("several AGENT or AV tracks", f"{path}: {int(is_focal.sum())} AGENT, "
                           f"{int(is_ego.sum())} AV tracks")
    return is_ego, is_focal


def _city_map(path: Path, city_name: str, config: ConvertConfig) -> CityMap:
    """The parsed map of the sequence's city from `--map-dir` (cached per process)."""
    map_dir = config.option("map_dir")
    if map_dir is None:
        raise SkipScenario("no map for city", f"{path}: city {city_name}, and no --map-dir given")
    try:
        city = load_city_map(Path(str(map_dir)), city_name)
    except MapFormatError as exc:
        raise SkipScenario("malformed city map", str(exc)) from exc
    if city is None:
        raise SkipScenario("no map for city", f"{path}: no pruned_argoverse_{city_name}_*_vector_map.xml in "
                           f"{map_dir}")
    return city
