"""One tracklog scenario (its rows of a drive CSV + the drive's GeoJSON map) -> a SmartPretrain Scenario.

Steps come from the data: dt is the median interval between the scenario's distinct timestamps, a row's step is
round((t - t0) / dt), and a scenario whose timestamps stray more than a quarter step from that grid is skipped.
The current step is the last observed one; the origin is the focal track's position there (z 0: the tracks are
2-D, so position z is ABSENT). Heading and velocity are the file's own (SOURCE). `--tracks complete` keeps the
tracks valid on every step plus the ego and the focal track.

What a reader uses of SmartPretrain: `SkipScenario` (a named reason; the run counts it and goes on),
`longer_than_horizon`, `select_tracks` (the track policy and its retention figures), `NativeTracks` +
`assemble_scenario` (padding, dtypes and metadata, the same for every dataset) and `MapBuilder` (geojson_map.py).
"""

from __future__ import annotations

import csv
import os
from functools import lru_cache
from pathlib import Path

import numpy as np
from smartpretrain.convert.assemble import NativeTracks, assemble_scenario, wrap_angle
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario, longer_than_horizon
from smartpretrain.convert.tracks import TrackStats, select_tracks
from smartpretrain.schema import AgentType, FieldSource, Scenario, TrackCategory

from sp_tracklog.discover import split_item
from sp_tracklog.format import COLUMNS, MAP_SUFFIX, ROLES, SOURCE_VERSION
from sp_tracklog.geojson_map import read_map

DATASET = "tracklog"
MAX_STEP_RESIDUAL = 0.25  # of a step: timestamps farther from the fixed-rate grid are not one rate
_NUMERIC = ("timestamp", "x", "y", "heading", "vx", "vy", "observed")


def read_scenario(item: str, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    """Convert the scenario `item` (`<drive>.csv#<scenario_id>`); SkipScenario for anything unusable."""
    csv_path, scenario_id = split_item(item)
    where = f"{csv_path} scenario {scenario_id}"
    rows = _scenario_rows(csv_path, scenario_id)
    step, times = _steps(rows["timestamp"], where, config)
    observed = rows["observed"] == 1
    if not observed.any():
        raise SkipScenario("no observed rows", where)
    current_step, num_native = int(step[observed].max()), int(step.max()) + 1

    track_ids, codes = np.unique(rows["track_id"], return_inverse=True)
    valid = np.zeros((len(track_ids), num_native), dtype=bool)
    valid[codes, step] = True
    if int(valid.sum()) != len(codes):
        raise SkipScenario("duplicate states", f"{where}: a track has two rows at one timestamp")
    first = np.full(len(track_ids), len(codes))
    np.minimum.at(first, codes, np.arange(len(codes)))
    is_ego, is_focal, agent_type = _roles(rows, first, where)
    focal = int(np.flatnonzero(is_focal)[0])
    if not valid[focal, current_step]:
        raise SkipScenario("focal track not observed at the current step", f"{where}: step {current_step}")

    dense = {name: np.zeros((len(track_ids), num_native)) for name in ("x", "y", "heading", "vx", "vy")}
    for name, grid in dense.items():
        grid[codes, step] = rows[name]
    origin = np.array([dense["x"][focal, current_step], dense["y"][focal, current_step], 0.0])
    keep, stats = select_tracks(valid, is_ego | is_focal, config.track_filter)
    tracks = NativeTracks(
        track_id=[str(t) for t in track_ids[keep]], agent_type=agent_type[keep],
        category=np.where(is_focal, TrackCategory.FOCAL, TrackCategory.UNSCORED)[keep], is_ego=is_ego[keep],
        is_focal=is_focal[keep], valid=valid[keep],
        position=np.stack([dense["x"][keep] - origin[0], dense["y"][keep] - origin[1]], axis=-1),
        heading=wrap_angle(dense["heading"][keep]), velocity=np.stack([dense["vx"][keep], dense["vy"][keep]], axis=-1))
    map_path = csv_path.with_suffix(MAP_SUFFIX)
    scenario = assemble_scenario(
        config, tracks, read_map(map_path, origin, config), dataset=DATASET, source_version=SOURCE_VERSION,
        split=split, scenario_id=scenario_id, dt=float(np.median(np.diff(times))), current_step=current_step,
        origin=origin, field_sources={"position_z": FieldSource.ABSENT, "heading": FieldSource.SOURCE,
                                      "velocity": FieldSource.SOURCE, "size": FieldSource.ABSENT},
        map_id=map_path.stem, start_timestamp_ns=int(round(float(times[0]) * 1e9)),
        source_attributes={"drive": csv_path.stem})
    return scenario, stats


def _steps(timestamps: np.ndarray, where: str, config: ConvertConfig) -> tuple[np.ndarray, np.ndarray]:
    """(each row's step, the distinct timestamps), on the scenario's own fixed rate."""
    times = np.unique(timestamps)
    if len(times) < 2:
        raise SkipScenario("too few timestamps", f"{where}: {len(times)} distinct timestamp(s)")
    dt = float(np.median(np.diff(times)))
    exact = (timestamps - times[0]) / dt
    step = np.rint(exact).astype(np.int64)
    worst = float(np.abs(exact - step).max())
    if worst > MAX_STEP_RESIDUAL:
        raise SkipScenario("irregular timestamps", f"{where}: a row lies {worst:.2f} steps off the {dt:g} s grid")
    if int(step.max()) + 1 > config.horizon:
        raise longer_than_horizon(where, int(step.max()) + 1, config.horizon)
    return step, times


def _roles(rows: dict[str, np.ndarray], first: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(is_ego, is_focal, agent type) per track, from each track's first row: one focal track, at most one ego."""
    roles = rows["role"][first]
    unknown = sorted(set(roles.tolist()) - set(ROLES))
    if unknown:
        raise SkipScenario("unknown role", f"{where}: {', '.join(unknown)}")
    is_ego, is_focal = roles == "ego", roles == "focal"
    if is_focal.sum() != 1 or is_ego.sum() > 1:
        raise SkipScenario("not one focal track", f"{where}: {int(is_focal.sum())} focal, {int(is_ego.sum())} ego")
    names = rows["type"][first].tolist()
    try:
        agent_type = np.array([AgentType[name.upper()] for name in names], dtype=np.uint8)
    except KeyError as exc:
        raise SkipScenario("unknown type", f"{where}: {exc.args[0].lower()}") from exc
    return is_ego, is_focal, agent_type


def _scenario_rows(csv_path: Path, scenario_id: str) -> dict[str, np.ndarray]:
    """The scenario's rows as column arrays (the drive parsed once per process: it holds many scenarios)."""
    try:
        stat = os.stat(csv_path)
    except OSError as exc:
        raise SkipScenario("unreadable csv", f"{csv_path}: {exc}") from exc
    drive = _parse_drive(str(csv_path), stat.st_size, stat.st_mtime_ns)
    if isinstance(drive, SkipScenario):
        raise drive
    if scenario_id not in drive:
        raise SkipScenario("scenario not in its drive", f"{csv_path}: no rows of scenario {scenario_id}")
    return drive[scenario_id]


@lru_cache(maxsize=4)
def _parse_drive(path: str, size: int, mtime_ns: int) -> dict[str, dict[str, np.ndarray]] | SkipScenario:
    """scenario id -> its columns (numbers as float64, the rest as strings); a bad file is one SkipScenario."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or ())]
            if missing:
                return SkipScenario("csv missing columns", f"{path}: {', '.join(missing)}")
            table: dict[str, list[str]] = {c: [] for c in COLUMNS}
            for row in reader:
                for c in COLUMNS:
                    table[c].append(row[c])
        numbers = {c: np.array(table[c], dtype=np.float64) for c in _NUMERIC}
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        return SkipScenario("unreadable csv", f"{path}: {exc}")
    except ValueError as exc:
        return SkipScenario("non-numeric value", f"{path}: {exc}")
    if not all(np.isfinite(v).all() for v in numbers.values()):
        return SkipScenario("non-finite values", path)
    columns = {**numbers, **{c: np.array(table[c], dtype=str) for c in ("scenario_id", "track_id", "type", "role")}}
    ids, inverse = np.unique(columns["scenario_id"], return_inverse=True)
    return {str(sid): {c: v[inverse == i] for c, v in columns.items()} for i, sid in enumerate(ids)}
