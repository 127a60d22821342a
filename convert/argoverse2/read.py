"""Argoverse 2 motion-forecasting scenario (parquet + log map json) -> schema v1 Scenario.

Reads the parquet with pyarrow and the json directly (several times faster than av2's pandas-based loaders, which
the tests use as the reference; bench/convert_av2.py measures both). Accepts both parquet layouts (16 columns, and
18 with map_id and slice_id). The current step is the last `observed` step and the native length is the parquet's
num_timestamps (only the observed steps in the test split), so nothing here hard-codes 50/110.
"""

from __future__ import annotations

from itertools import chain
from operator import itemgetter
from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from smartpretrain.convert.argoverse2.discover import NATIVE_SUFFIXES, scenario_files
from smartpretrain.convert.assemble import NativeTracks, assemble_scenario, wrap_angle
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario, longer_than_horizon
from smartpretrain.convert.gc_pause import gc_paused
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.convert.tracks import TrackStats, select_tracks
from smartpretrain.schema import (
    AgentType,
    EdgeType,
    FieldSource,
    LaneType,
    MarkType,
    PolylineType,
    Scenario,
    TrackCategory,
)

DATASET = "argoverse2"
NATIVE_DT_S = 0.1  # AV2 is recorded at 10 Hz; a scenario whose timestamps say otherwise is skipped
DT_TOLERANCE = 1e-3
EGO_TRACK_ID = "AV"
REQUIRED_COLUMNS = ("observed", "track_id", "object_type", "object_category", "timestep", "position_x",
                    "position_y", "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp",
                    "end_timestamp", "num_timestamps", "focal_track_id", "city")
OPTIONAL_COLUMNS = ("map_id", "slice_id")
_AGENT_TYPES = {t.name.lower(): t for t in AgentType}


def _read_table(path: Path) -> pa.Table:
    if not path.is_file():
        raise SkipScenario("missing parquet", str(path))
    try:
        table = pq.ParquetFile(path).read(use_threads=False)  # faster than read_table's dataset path
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... for damaged files
        raise SkipScenario("corrupt parquet", f"{path}: {exc}") from exc
    missing = [c for c in REQUIRED_COLUMNS if c not in table.column_names]
    if missing:
        raise SkipScenario("parquet missing columns", f"{path}: {', '.join(missing)}")
    if table.num_rows == 0:
        raise SkipScenario("empty scenario", f"{path} has no rows")
    return table


def _read_map_json(path: Path) -> dict:
    if not path.is_file():
        raise SkipScenario("missing map json", str(path))
    try:
        data = orjson.loads(path.read_bytes())
        for key in ("lane_segments", "drivable_areas"):
            if not isinstance(data[key], dict):
                raise TypeError(f"{key} is not an object")
    except Exception as exc:
        raise SkipScenario("malformed map json", f"{path}: {type(exc).__name__}: {exc}") from exc
    return data


_SCALAR_COLUMNS = ("scenario_id", "num_timestamps", "start_timestamp", "end_timestamp", "focal_track_id", "city")


def _scalars(table: pa.Table) -> dict:
    """Per-scenario columns (constant down the table) from the first row, in one conversion."""
    names = [c for c in _SCALAR_COLUMNS + OPTIONAL_COLUMNS if c in table.column_names]
    return table.select(names).slice(0, 1).to_pylist()[0]


_XYZ = itemgetter("x", "y", "z")
_LANE_PARTS = ("centerline", "left_lane_boundary", "right_lane_boundary")
_LANE_LINKS = (EdgeType.PREDECESSOR, EdgeType.SUCCESSOR, EdgeType.LEFT_NEIGHBOR, EdgeType.RIGHT_NEIGHBOR)


def _polyline_label(index: int, lanes: list, crossings: list, areas: list) -> str:
    """Name the polyline at `index` of the reading order below, for error messages."""
    if index < 3 * len(lanes):
        return f"lane {lanes[index // 3].get('id')} {_LANE_PARTS[index % 3]}"
    index -= 3 * len(lanes)
    if index < len(crossings):
        return f"pedestrian crossing {crossings[index].get('id')}"
    return f"drivable area {areas[index - len(crossings)].get('id')}"


def build_map(data: dict, path: Path, origin: np.ndarray, config: ConvertConfig) -> dict[str, np.ndarray]:
    """Lanes (centerline + both boundaries), crossings, drivable areas, with links by polyline index.

    All point dicts are converted with one numpy call, in the final polyline order, because that conversion is
    the converter's hottest loop.
    """
    builder = MapBuilder()
    try:
        lanes = list(data["lane_segments"].values())
        crossings = list(data.get("pedestrian_crossings", {}).values())
        areas = list(data["drivable_areas"].values())
        point_lists: list[list] = [lane[part] for lane in lanes for part in _LANE_PARTS]
        for crossing in crossings:  # one closed outline: edge1 forward, edge2 backward, back to the start
            edge1, edge2 = crossing["edge1"], crossing["edge2"]
            point_lists.append(edge1 + edge2[::-1] + edge1[:1])
        for area in areas:  # closed: first point repeated at the end unless the source already does
            outline = area["area_boundary"]
            point_lists.append(outline + outline[:1] if outline and outline[0] != outline[-1] else outline)
        counts = np.array([len(points) for points in point_lists], dtype=np.int64)
        if len(counts) and counts.min() == 0:
            what = _polyline_label(int(np.argmin(counts)), lanes, crossings, areas)
            raise SkipScenario("malformed map json", f"{path}: {what} has no points")
        # A flat float stream into fromiter: faster than np.array over a list of (x, y, z) tuples.
        flat = np.fromiter(chain.from_iterable(map(_XYZ, chain.from_iterable(point_lists))), dtype=np.float64,
                           count=3 * int(counts.sum())).reshape(-1, 3)
        finite = np.isfinite(flat).all(axis=1)
        if not finite.all():
            row = int(np.flatnonzero(~finite)[0])
            what = _polyline_label(int(np.searchsorted(np.cumsum(counts), row, side="right")), lanes, crossings,
                                   areas)
            raise SkipScenario("malformed map json", f"{path}: {what} has non-finite coordinates")

        lane_ids = np.array([int(lane["id"]) for lane in lanes], dtype=np.int64)
        num_lanes = len(lanes)
        types = np.tile(np.array([PolylineType.LANE_CENTERLINE, PolylineType.LANE_BOUNDARY,
                                  PolylineType.LANE_BOUNDARY], dtype=np.uint8), num_lanes)
        lane_type = np.zeros(3 * num_lanes, dtype=np.uint8)
        lane_type[0::3] = [LaneType[lane["lane_type"]] for lane in lanes]
        mark_type = np.zeros(3 * num_lanes, dtype=np.uint8)
        mark_type[1::3] = [MarkType[lane["left_lane_mark_type"]] for lane in lanes]
        mark_type[2::3] = [MarkType[lane["right_lane_mark_type"]] for lane in lanes]
        is_intersection = np.zeros(3 * num_lanes, dtype=bool)
        is_intersection[0::3] = [bool(lane["is_intersection"]) for lane in lanes]
        lane_points = int(counts[: 3 * num_lanes].sum())
        builder.extend(flat[:lane_points], counts[: 3 * num_lanes], types, np.repeat(lane_ids, 3),
                       lane_type=lane_type, mark_type=mark_type, is_intersection=is_intersection)
        crossing_points = int(counts[3 * num_lanes: 3 * num_lanes + len(crossings)].sum())
        builder.extend(flat[lane_points: lane_points + crossing_points],
                       counts[3 * num_lanes: 3 * num_lanes + len(crossings)], PolylineType.CROSSWALK,
                       [int(c["id"]) for c in crossings])
        builder.extend(flat[lane_points + crossing_points:], counts[3 * num_lanes + len(crossings):],
                       PolylineType.DRIVABLE_AREA, [int(a["id"]) for a in areas])

        centerlines = 3 * np.arange(num_lanes)
        builder.link(centerlines, EdgeType.LEFT_BOUNDARY, centerlines + 1)
        builder.link(centerlines, EdgeType.RIGHT_BOUNDARY, centerlines + 2)
        centerline_of = {int(lane_id): 3 * i for i, lane_id in enumerate(lane_ids.tolist())}
        links: dict[EdgeType, tuple[list[int], list[int]]] = {r: ([], []) for r in _LANE_LINKS}
        for lane, src in zip(lanes, centerlines.tolist()):
            targets = [(EdgeType.PREDECESSOR, t) for t in lane["predecessors"]]
            targets += [(EdgeType.SUCCESSOR, t) for t in lane["successors"]]
            for relation, key in ((EdgeType.LEFT_NEIGHBOR, "left_neighbor_id"),
                                  (EdgeType.RIGHT_NEIGHBOR, "right_neighbor_id")):
                if lane.get(key) is not None:
                    targets.append((relation, lane[key]))
            for relation, target in targets:
                dst = centerline_of.get(int(target))
                if dst is None:
                    builder.link_external(src, relation, int(target))
                else:
                    links[relation][0].append(src)
                    links[relation][1].append(dst)
        for relation, (srcs, dsts) in links.items():
            builder.link(np.array(srcs, dtype=np.int64), relation, np.array(dsts, dtype=np.int64))
    except SkipScenario:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise SkipScenario("malformed map json", f"{path}: {type(exc).__name__}: {exc}") from exc
    return builder.build(origin, config.map_spacing_m, config.map_tolerance_m)


def read_scenario(scenario_dir: Path | str, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    """Convert one scenario folder; raises SkipScenario with a reason for anything unusable."""
    with gc_paused():
        return _read_scenario(Path(scenario_dir), split, config)


def _read_scenario(scenario_dir: Path, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    parquet_path, map_path = scenario_files(scenario_dir)
    if not parquet_path.exists() and not map_path.exists():
        found = sorted(f.name for f in scenario_dir.iterdir() if f.suffix in NATIVE_SUFFIXES) \
            if scenario_dir.is_dir() else []
        raise SkipScenario("misnamed scenario files", f"{scenario_dir}: no {parquet_path.name} or {map_path.name}; "
                           f"found {', '.join(found) or 'neither'}")
    table = _read_table(parquet_path)
    map_data = _read_map_json(map_path)
    scalars = _scalars(table)
    scenario_id = str(scalars["scenario_id"])
    num_timestamps = _checked_timing(parquet_path, scalars)

    track_codes = pc.dictionary_encode(table.column("track_id")).combine_chunks()
    track_ids = track_codes.dictionary.to_pylist()
    row_track = np.asarray(track_codes.indices)  # much cheaper than Array.to_numpy() on these indices
    step = table.column("timestep").to_numpy()
    observed = table.column("observed").to_numpy(zero_copy_only=False)
    columns = {c: table.column(c).to_numpy() for c in ("position_x", "position_y", "heading", "velocity_x",
                                                        "velocity_y")}
    bad = ~np.isfinite(np.stack(list(columns.values()), axis=1)).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise SkipScenario("non-finite values", f"{parquet_path}: scenario {scenario_id}, track "
                           f"{track_ids[row_track[row]]}, step {int(step[row])} (and {int(bad.sum()) - 1} more)")
    current_step, num_native = _native_steps(parquet_path, step, observed, num_timestamps, config)
    valid = _valid_steps(parquet_path, row_track, step, len(track_ids), num_native)

    focal_id = str(scalars["focal_track_id"])
    if focal_id not in track_ids:
        raise SkipScenario("focal track missing", f"{parquet_path}: focal_track_id {focal_id} not among tracks")
    focal = track_ids.index(focal_id)
    is_focal = np.zeros(len(track_ids), dtype=bool)
    is_focal[focal] = True
    is_ego = np.array([t == EGO_TRACK_ID for t in track_ids])
    agent_type, category = _track_attributes(parquet_path, table, row_track, len(track_ids))
    # Focal, AV and scored tracks stay whatever their length: they are what AV2 scores.
    keep, stats = select_tracks(valid, is_focal | is_ego | (category == TrackCategory.SCORED), config.track_filter)

    focal_rows = (row_track == focal) & (step == current_step)
    if not focal_rows.any():
        raise SkipScenario("focal track not observed at the current step", str(parquet_path))
    r = int(np.flatnonzero(focal_rows)[0])
    origin = np.array([columns["position_x"][r], columns["position_y"][r], 0.0])
    position, heading, velocity = _dense_states(columns, keep, row_track, step, num_native, origin)
    tracks = NativeTracks(track_id=[track_ids[i] for i in np.flatnonzero(keep)], agent_type=agent_type[keep],
                          category=category[keep], is_ego=is_ego[keep], is_focal=is_focal[keep], valid=valid[keep],
                          position=position, heading=heading, velocity=velocity)

    map_arrays = build_map(map_data, map_path, origin, config)
    attributes = {"focal_track_id": focal_id, "parquet_columns": str(table.num_columns)}
    map_id = "" if scalars.get("map_id") is None else str(scalars["map_id"])
    if scalars.get("slice_id") is not None:
        attributes["slice_id"] = str(scalars["slice_id"])

    scenario = assemble_scenario(
        config, tracks, map_arrays, dataset=DATASET, source_version="av2-motion-forecasting", split=split,
        scenario_id=scenario_id, dt=NATIVE_DT_S, current_step=current_step, origin=origin,
        field_sources={"position_z": FieldSource.ABSENT, "heading": FieldSource.SOURCE,
                       "velocity": FieldSource.SOURCE, "size": FieldSource.ABSENT},
        city=str(scalars["city"]), map_id=map_id, start_timestamp_ns=int(round(float(scalars["start_timestamp"]))),
        source_attributes=attributes,
    )
    return scenario, stats


def _checked_timing(parquet_path: Path, scalars: dict) -> int:
    """num_timestamps, once the start and end timestamps say 10 Hz."""
    num_timestamps = int(scalars["num_timestamps"])
    start_ns, end_ns = float(scalars["start_timestamp"]), float(scalars["end_timestamp"])
    if num_timestamps < 2:
        raise SkipScenario("too few timestamps", f"{parquet_path}: num_timestamps={num_timestamps}")
    dt = (end_ns - start_ns) / (num_timestamps - 1) / 1e9
    if abs(dt - NATIVE_DT_S) > DT_TOLERANCE * NATIVE_DT_S:
        raise SkipScenario("timestamps not 10 Hz", f"{parquet_path}: scenario {scalars['scenario_id']} has "
                           f"dt={dt:.6f} s")
    return num_timestamps


def _native_steps(parquet_path: Path, step: np.ndarray, observed: np.ndarray, num_timestamps: int,
                  config: ConvertConfig) -> tuple[int, int]:
    """(current step = the last observed one, native length: num_timestamps, or only the observed steps in the
    test split)."""
    if step.min() < 0 or step.max() >= num_timestamps:
        raise SkipScenario("timestep out of range", f"{parquet_path}: steps {step.min()}..{step.max()} "
                           f"with num_timestamps={num_timestamps}")
    if not observed.any():
        raise SkipScenario("no observed steps", str(parquet_path))
    current_step = int(step[observed].max())
    num_native = num_timestamps if (~observed).any() else current_step + 1
    if num_native > config.horizon:
        raise longer_than_horizon(str(parquet_path), num_native, config.horizon)
    return current_step, num_native


def _valid_steps(parquet_path: Path, row_track: np.ndarray, step: np.ndarray, num_tracks: int,
                 num_native: int) -> np.ndarray:
    """[A, N] bool: where each track has a row; two rows of one track at one step are refused."""
    flat = row_track.astype(np.int64) * num_native + step
    valid = np.zeros(num_tracks * num_native, dtype=bool)
    valid[flat] = True
    if int(valid.sum()) != len(flat):  # fewer cells than rows: some track has two rows for one step
        raise SkipScenario("duplicate states", f"{parquet_path}: a track has two rows for one timestep")
    return valid.reshape(num_tracks, num_native)


def _track_attributes(parquet_path: Path, table: pa.Table, row_track: np.ndarray, num_tracks: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(agent type, category) per track, from each track's first row."""
    first_row = np.full(num_tracks, len(row_track), dtype=np.int64)
    np.minimum.at(first_row, row_track, np.arange(len(row_track)))
    type_names = table.column("object_type").take(pa.array(first_row)).to_pylist()
    try:
        agent_type = np.array([_AGENT_TYPES[t] for t in type_names], dtype=np.uint8)
    except KeyError as exc:
        raise SkipScenario("unknown object_type", f"{parquet_path}: {exc}") from exc
    category = table.column("object_category").to_numpy()[first_row]
    if category.min() < 0 or category.max() > max(TrackCategory):
        raise SkipScenario("unknown object_category", f"{parquet_path}: {sorted(set(category.tolist()))}")
    return agent_type, category


def _dense_states(columns: dict[str, np.ndarray], keep: np.ndarray, row_track: np.ndarray, step: np.ndarray,
                  num_native: int, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense [A, N] position (relative to the origin), heading and velocity of the kept tracks, from their rows."""
    new_index = np.cumsum(keep) - 1
    rows = keep[row_track]
    a, t = new_index[row_track[rows]], step[rows]
    num_kept = int(keep.sum())
    position = np.zeros((num_kept, num_native, 2))
    position[a, t, 0] = columns["position_x"][rows] - origin[0]
    position[a, t, 1] = columns["position_y"][rows] - origin[1]
    heading = np.zeros((num_kept, num_native))
    heading[a, t] = wrap_angle(columns["heading"][rows])
    velocity = np.zeros((num_kept, num_native, 2))
    velocity[a, t, 0] = columns["velocity_x"][rows]
    velocity[a, t, 1] = columns["velocity_y"][rows]
    return position, heading, velocity
