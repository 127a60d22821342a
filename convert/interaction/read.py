"""One INTERACTION case (a slice of a recording, or a benchmark case) + its scene's lanelet2 map -> schema v1.

Steps: step k of a case is its k-th frame (frame - the case's first frame); `dt` is the files' frame interval
(100 ms). A recording's case has history + future steps; a benchmark case as many as its frames span (40 in
train/val, 10 in the test files, whose future is hidden). The current step is the history's last frame
(`--history-steps`, default 10: the benchmark's 1 s).

Fields: x, y -> position (z ABSENT); vx, vy -> velocity (SOURCE); psi_rad -> heading (SOURCE) and length, width ->
size (height 0) where the track has them (vehicles). Pedestrian and bicycle tracks have no psi_rad: their heading
is derived causally from their own velocity, atan2(vy, vx) at the latest step <= k moving at >= 0.5 m/s, held
while slower, `heading_valid` false before they first move; `field_sources.heading` is then DERIVED for the case
(SOURCE where every kept track carries psi_rad) and `source_attributes.derived_heading_tracks` counts them.

Types: car, truck -> VEHICLE; bus -> BUS; motorcycle -> MOTORCYCLIST; bicycle -> CYCLIST; pedestrian and
"pedestrian/bicycle" (the dataset does not tell them apart) -> PEDESTRIAN. Roles and origin: roles.py (origin =
that track's position at the current step, z = 0). Map: the whole scene map (an INTERACTION map covers one
location, a few hundred metres), lanelet_map.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.convert.assemble import NativeTracks, assemble_scenario, wrap_angle
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario, longer_than_horizon
from smartpretrain.convert.gc_pause import gc_paused
from smartpretrain.convert.interaction.lanelet_map import load_map
from smartpretrain.convert.interaction.layout import Item, parse_item
from smartpretrain.convert.interaction.roles import Roles, case_roles, origin_track
from smartpretrain.convert.interaction.slicing import DEFAULT_FUTURE_STEPS, DEFAULT_HISTORY_STEPS
from smartpretrain.convert.interaction.track_csv import TrackTable, load_tables
from smartpretrain.convert.tracks import TrackStats, select_tracks
from smartpretrain.schema import AgentType, FieldSource, Scenario, TrackCategory

DATASET = "interaction"
SOURCE_VERSION = "interaction-dataset-v1.2"
HEADING_MIN_SPEED = 0.5  # m/s: below it the direction of a pedestrian's velocity is noise
AGENT_TYPES = {"car": AgentType.VEHICLE, "truck": AgentType.VEHICLE, "bus": AgentType.BUS,
               "motorcycle": AgentType.MOTORCYCLIST, "bicycle": AgentType.CYCLIST,
               "pedestrian": AgentType.PEDESTRIAN, "pedestrian/bicycle": AgentType.PEDESTRIAN}
_NOT_VEHICLES = frozenset({"pedestrian", "pedestrian/bicycle", "bicycle"})


def held_heading(velocity: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(heading [A, N], heading_valid [A, N]) from velocities [A, N, 2]: the direction of the latest step <= k
    moving at >= HEADING_MIN_SPEED (reads steps <= k only)."""
    steps = np.broadcast_to(np.arange(valid.shape[1]), valid.shape)
    moving = valid & (np.hypot(velocity[..., 0], velocity[..., 1]) >= HEADING_MIN_SPEED)
    last = np.maximum.accumulate(np.where(moving, steps, -1), axis=1)
    usable = valid & (last >= 0)
    raw = np.arctan2(velocity[..., 1], velocity[..., 0])
    return np.where(usable, np.take_along_axis(raw, np.clip(last, 0, None), axis=1), 0.0), usable


def read_scenario(item: str, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    """Convert one case; raises SkipScenario with a reason for anything unusable."""
    with gc_paused():
        return _read_scenario(parse_item(item), str(item), split, config)


def _case_rows(table: TrackTable, item: Item, config: ConvertConfig) -> tuple[np.ndarray, int, int, int]:
    """(the case's rows, its first frame, native steps, current step), checked against the options."""
    history = int(config.option("history_steps") or DEFAULT_HISTORY_STEPS)
    if item.recorded:
        future = int(config.option("future_steps") if config.option("future_steps") is not None
                     else DEFAULT_FUTURE_STEPS)
        first, num_native = int(item.start_frame or 0), history + future
        rows = np.flatnonzero((table.frame >= first) & (table.frame < first + num_native))
    else:
        rows = np.flatnonzero(table.case_id == item.case_id) if table.case_id is not None else np.zeros(0, int)
        if not len(rows):
            raise SkipScenario("case not found", f"{item.files[0]}: no rows of case_id {item.case_id}")
        first = int(table.frame[rows].min())
        num_native = int(table.frame[rows].max()) - first + 1
    if not len(rows):
        raise SkipScenario("empty case", f"{item.files[0]}: no rows in frames {first}..{first + num_native - 1}")
    if num_native < history:
        raise SkipScenario("case shorter than its history", f"{item.files[0]}: case {item.scenario_id} spans "
                           f"{num_native} frames, --history-steps is {history}")
    if num_native > config.horizon:
        raise longer_than_horizon(f"{item.files[0]}#{item.scenario_id}", num_native, config.horizon)
    return rows, first, num_native, history - 1


@dataclass(frozen=True)
class _CaseTracks:
    """The case's tracks (first-appearance order) and where each of its rows goes."""

    ids: list[str]
    types: list[str]
    row_track: np.ndarray  # [R] index into ids
    row_step: np.ndarray  # [R]
    valid: np.ndarray  # [A, N]
    codes: np.ndarray  # [A] index into the table's tracks
    to_predict: np.ndarray | None  # [A], where the file has the column
    interesting: np.ndarray | None


def _case_tracks(table: TrackTable, rows: np.ndarray, first: int, num_native: int, where: str) -> _CaseTracks:
    codes = table.track[rows]
    present, first_rows = np.unique(codes, return_index=True)
    order = present[np.argsort(first_rows, kind="stable")]
    local = np.empty(int(order.max()) + 1, dtype=np.int64)
    local[order] = np.arange(len(order))
    a, t = local[codes], table.frame[rows] - first
    valid = np.zeros((len(order), num_native), dtype=bool)
    valid[a, t] = True
    if int(valid.sum()) != len(rows):
        raise SkipScenario("duplicate states", f"{where}: a track has two rows in one frame")
    types = [table.agent_types[i] for i in order]
    unknown = sorted(set(types) - set(AGENT_TYPES))
    if unknown:
        raise SkipScenario("unknown agent_type", f"{where}: {', '.join(map(repr, unknown))} (known: "
                           f"{', '.join(AGENT_TYPES)})")
    flags: list[np.ndarray | None] = [None, None]
    if table.benchmark is not None:
        for k, name in enumerate(("track_to_predict", "interesting_agent")):
            flag = np.zeros(len(order), dtype=np.int64)
            np.maximum.at(flag, a, table.benchmark[name][rows])
            flags[k] = flag
    return _CaseTracks([table.track_ids[i] for i in order], types, a, t, valid, order, *flags)


def _native_tracks(table: TrackTable, rows: np.ndarray, case: _CaseTracks, keep: np.ndarray, roles: Roles,
                   origin: np.ndarray) -> NativeTracks:
    """The kept tracks' dense arrays (module doc: which fields are the source's and which derived)."""
    def dense(name: str) -> np.ndarray:
        out = np.zeros(case.valid.shape)
        out[case.row_track, case.row_step] = table.columns[name][rows]
        return out[keep]

    valid = case.valid[keep]
    velocity = np.stack([dense("vx"), dense("vy")], axis=-1)
    has_heading = table.has_heading[case.codes][keep][:, None]
    derived, derived_valid = held_heading(velocity, valid)
    has_size = table.has_size[case.codes][keep][:, None]
    size = np.stack([np.where(has_size, dense("length"), 0.0), np.where(has_size, dense("width"), 0.0),
                     np.zeros(valid.shape)], axis=-1)
    kept = np.flatnonzero(keep)
    return NativeTracks(
        track_id=[case.ids[i] for i in kept],
        agent_type=np.array([AGENT_TYPES[case.types[i]] for i in kept], dtype=np.uint8),
        category=roles.category[keep], is_ego=np.zeros(len(kept), dtype=bool), valid=valid,
        position=np.stack([dense("x") - origin[0], dense("y") - origin[1]], axis=-1),
        heading=np.where(has_heading, wrap_angle(dense("psi_rad")), derived), velocity=velocity, size=size,
        heading_valid=np.where(has_heading, valid, derived_valid), is_focal=roles.is_focal[keep],
        is_interest=roles.is_interest[keep])


def _read_scenario(item: Item, where: str, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    table = load_tables(list(item.files))
    if item.unreadable:
        raise SkipScenario("unreadable csv", f"{where}: its frame_id or case_id column could not be scanned")
    template = load_map(item.map_path)
    rows, first, num_native, current = _case_rows(table, item, config)
    case = _case_tracks(table, rows, first, num_native, where)
    is_vehicle = np.array([kind not in _NOT_VEHICLES for kind in case.types])
    roles = case_roles(split, is_vehicle, case.valid.all(axis=1), case.to_predict, case.interesting)
    anchor = origin_track(case.valid[:, current], roles, f"{where}: step {current}")
    anchor_row = rows[(case.row_track == anchor) & (case.row_step == current)][0]
    origin = np.array([table.columns["x"][anchor_row], table.columns["y"][anchor_row], 0.0])
    keep, stats = select_tracks(case.valid, roles.is_focal | (roles.category == TrackCategory.SCORED),
                                config.track_filter)
    tracks = _native_tracks(table, rows, case, keep, roles, origin)
    has_heading = table.has_heading[case.codes][keep]
    attributes = {"layout": "recorded" if item.recorded else "benchmark", "scene": item.scene,
                  "first_frame": str(first), "scored_set": roles.rule, "map_lanes": str(template.num_lanes),
                  "derived_heading_tracks": str(int((~has_heading).sum()))}
    if item.recorded:
        attributes["recording"] = item.files[0].stem.rsplit("_", 1)[-1]
    else:
        attributes["case_id"] = str(item.case_id)
    start_ms = int(table.timestamp_ms[rows].min() - (table.frame[rows].min() - first) * table.dt_ms)
    scenario = assemble_scenario(
        config, tracks, template.build(origin, config), dataset=DATASET, source_version=SOURCE_VERSION, split=split,
        scenario_id=item.scenario_id, dt=table.dt_ms / 1000.0, current_step=current, origin=origin,
        field_sources={"position_z": FieldSource.ABSENT,
                       "heading": FieldSource.SOURCE if has_heading.all() else FieldSource.DERIVED,
                       "velocity": FieldSource.SOURCE,
                       "size": FieldSource.SOURCE if table.has_size[case.codes][keep].any() else FieldSource.ABSENT},
        city=item.scene, map_id=item.map_path.stem, start_timestamp_ns=start_ms * 1_000_000,
        source_attributes=attributes)
    return scenario, stats
