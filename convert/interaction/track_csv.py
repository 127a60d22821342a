"""INTERACTION track CSVs -> checked columns (`TrackTable`), each file parsed once per process.

Columns (the dataset's README): `track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width`.
Pedestrian files (`pedestrian_tracks_*.csv`, ids "P1", ...) have no `psi_rad,length,width`, and in the benchmark's
case files (`case_id` first; `track_to_predict,interesting_agent` in the test files) those cells are empty for
pedestrians and bicycles. A track either has psi_rad (length, width) on every row or on none: a track with some
empty cells, a non-finite or unparsable value, a frame whose timestamp is off the file's frame grid, or a track
with two rows in one frame is refused, naming the file, the line and the column.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pv
from smartpretrain.convert.errors import SkipScenario

REQUIRED = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy")
OPTIONAL = ("psi_rad", "length", "width")  # vehicles only
BENCHMARK = ("track_to_predict", "interesting_agent")  # the test files of the prediction benchmark
CASE_COLUMN = "case_id"
_FLOATS = ("x", "y", "vx", "vy", *OPTIONAL, CASE_COLUMN, *BENCHMARK)
_TYPES = {"track_id": pa.string(), "frame_id": pa.int64(), "timestamp_ms": pa.int64(), "agent_type": pa.string(),
          **{name: pa.float64() for name in _FLOATS}}
_GRID_TOLERANCE_MS = 1


@dataclass(frozen=True)
class TrackTable:
    """One or more track files of a recording (or one case file), rows in file order (vehicles first)."""

    paths: tuple[str, ...]
    track_ids: list[str]  # in order of first appearance
    track: np.ndarray  # [R] index into track_ids
    frame: np.ndarray  # [R] int64
    timestamp_ms: np.ndarray  # [R] int64
    agent_types: list[str]  # per track (its first row's agent_type)
    columns: dict[str, np.ndarray]  # x, y, vx, vy, psi_rad, length, width [R] float64 (NaN: empty)
    has_heading: np.ndarray  # [A] bool: the track carries psi_rad
    has_size: np.ndarray  # [A] bool: the track carries length and width
    dt_ms: int  # the frame interval, from the timestamps
    case_id: np.ndarray | None = None  # [R] int64 in case files
    benchmark: dict[str, np.ndarray] | None = None  # track_to_predict, interesting_agent per row, where given

    @property
    def num_rows(self) -> int:
        return len(self.frame)


def _bad_cell(path: Path, column: str, message: str) -> SkipScenario:
    """The named skip of a cell pyarrow could not convert: the first bad line found with the csv module."""
    kind = _TYPES.get(column)
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        reader = csv.DictReader(f)
        for line, row in enumerate(reader, start=2):
            value = row.get(column)
            if value in (None, ""):
                continue
            try:
                int(value) if kind == pa.int64() else float(value)
            except ValueError:
                return SkipScenario("bad csv value", f"{path}: line {line}, column {column}: {value!r}")
    return SkipScenario("bad csv value", f"{path}: column {column}: {message}")


def _read(path: Path) -> pa.Table:
    try:
        header = path.open(encoding="utf-8", errors="replace").readline().strip().split(",")
    except OSError as exc:
        raise SkipScenario("unreadable csv", f"{path}: {exc.strerror or exc}") from exc
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise SkipScenario("csv missing columns", f"{path}: {', '.join(missing)} (header: {','.join(header)})")
    types = {name: kind for name, kind in _TYPES.items() if name in header}
    try:
        return pv.read_csv(path, convert_options=pv.ConvertOptions(column_types=types, strings_can_be_null=False),
                           read_options=pv.ReadOptions(use_threads=False))
    except pa.ArrowInvalid as exc:
        text = str(exc)
        for number, name in enumerate(header):
            if f"column #{number}:" in text or f"column #{number} " in text:
                raise _bad_cell(path, name, text) from exc
        raise SkipScenario("bad csv value", f"{path}: {text}") from exc


class _Lines:
    """Where a row of the concatenated files is: its file and line (line 1 is the header)."""

    def __init__(self, paths: list[Path], counts: list[int]) -> None:
        self.paths = paths
        self.starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def of(self, rows: np.ndarray) -> tuple[int, str]:
        """(the first row in the mask, "<file>: line <n>")."""
        row = int(np.flatnonzero(rows)[0])
        k = int(np.searchsorted(self.starts, row, side="right")) - 1
        return row, f"{self.paths[k]}: line {row - int(self.starts[k]) + 2}"


def _floats(path: Path, table: pa.Table) -> dict[str, np.ndarray]:
    """The float columns as arrays (NaN where empty), once x, y, vx, vy are there and finite on every row."""
    out: dict[str, np.ndarray] = {}
    for name in ("x", "y", "vx", "vy", *OPTIONAL):
        if name not in table.column_names:
            out[name] = np.full(table.num_rows, math.nan)
            continue
        column = table.column(name)
        values = column.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
        empty = np.asarray(column.is_null(), dtype=bool)
        bad = ~np.isfinite(values) & (~empty if name in OPTIONAL else True)
        if bad.any():
            row, where = _Lines([path], [len(values)]).of(bad)
            what = "an empty cell" if empty[row] else f"non-finite value {values[row]}"
            raise SkipScenario("bad csv value", f"{where}, column {name}: {what}")
        out[name] = np.where(empty, math.nan, values)
    return out


def _per_track(lines: _Lines, track: np.ndarray, present: np.ndarray, num_tracks: int, what: str) -> np.ndarray:
    """[A] bool: tracks whose every row has the value; a track with only some rows having it is refused."""
    rows_with = np.bincount(track, weights=present, minlength=num_tracks)
    rows = np.bincount(track, minlength=num_tracks)
    partial = (rows_with > 0) & (rows_with < rows)
    if partial.any():
        _, where = lines.of(partial[track] & ~present)
        raise SkipScenario("csv missing values", f"{where}: empty {what} in a track that has it on other rows")
    return rows_with == rows


def _frame_grid(lines: _Lines, frame: np.ndarray, timestamp: np.ndarray) -> int:
    """The frame interval in ms, once every timestamp lies on timestamp = t0 + (frame - f0) * dt."""
    files = ", ".join(map(str, lines.paths))
    if len(frame) == 0:
        raise SkipScenario("empty csv", f"{files}: no rows")
    order = np.argsort(frame, kind="stable")
    frames, first = np.unique(frame[order], return_index=True)
    if len(frames) < 2:
        raise SkipScenario("too few frames", f"{files}: one frame only")
    stamps = timestamp[order][first]
    dt = int(round((stamps[-1] - stamps[0]) / (frames[-1] - frames[0])))
    off = np.abs(timestamp - (stamps[0] + (frame - frames[0]) * dt)) > _GRID_TOLERANCE_MS
    if dt <= 0 or off.any():
        row, where = lines.of(off if off.any() else np.ones(1, dtype=bool))
        raise SkipScenario("timestamps off the frame grid", f"{where}: frame {int(frame[row])} at "
                           f"{int(timestamp[row])} ms, expected frames {dt} ms apart")
    return dt


def _integers(path: Path, table: pa.Table, name: str) -> np.ndarray:
    """An integer column written as numbers ("1.0" in the benchmark's files); empty or fractional cells refused."""
    values = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
    bad = ~np.isfinite(values) | (values != np.round(values))
    if bad.any():
        row, where = _Lines([path], [len(values)]).of(bad)
        what = "an empty cell" if np.isnan(values[row]) else repr(float(values[row]))
        raise SkipScenario("bad csv value", f"{where}, column {name}: {what}")
    return values.astype(np.int64)


def parse_tables(paths: list[Path]) -> TrackTable:
    """Read and check one recording's track files (or one case file): rows concatenated in the order given."""
    tables = [_read(p) for p in paths]
    if len({tuple(sorted(set(t.column_names) & {CASE_COLUMN, *BENCHMARK})) for t in tables}) > 1:
        raise SkipScenario("csv layouts differ", f"{', '.join(map(str, paths))}: case/benchmark columns differ")
    lines = _Lines(paths, [t.num_rows for t in tables])
    per_file = [_floats(p, t) for p, t in zip(paths, tables)]
    columns = {name: np.concatenate([f[name] for f in per_file]) for name in ("x", "y", "vx", "vy", *OPTIONAL)}
    # Codes in order of first appearance (arrow's dictionary encoding), the schema's row order.
    ids = pa.concat_arrays([t.column("track_id").combine_chunks() for t in tables])
    codes = pc.dictionary_encode(ids)  # on an Array: ~100x faster than on a ChunkedArray here
    track = np.asarray(codes.indices).astype(np.int64)
    track_ids = [str(x) for x in codes.dictionary.to_pylist()]
    first_row = np.full(len(track_ids), len(track), dtype=np.int64)
    np.minimum.at(first_row, track, np.arange(len(track)))
    agent_column = pa.concat_arrays([t.column("agent_type").combine_chunks() for t in tables])
    agent_types = [str(x) for x in agent_column.take(pa.array(first_row)).to_pylist()]
    frame = np.concatenate([t.column("frame_id").to_numpy() for t in tables]).astype(np.int64)
    stamp = np.concatenate([t.column("timestamp_ms").to_numpy() for t in tables]).astype(np.int64)
    has_heading = _per_track(lines, track, ~np.isnan(columns["psi_rad"]), len(track_ids), "psi_rad")
    sized = ~np.isnan(columns["length"]) & ~np.isnan(columns["width"])
    has_size = _per_track(lines, track, sized, len(track_ids), "length/width")
    case = np.concatenate([_integers(p, t, CASE_COLUMN) for p, t in zip(paths, tables)]) \
        if CASE_COLUMN in tables[0].column_names else None
    benchmark = {name: np.concatenate([_integers(p, t, name) for p, t in zip(paths, tables)])
                 for name in BENCHMARK if name in tables[0].column_names} or None
    return TrackTable(tuple(map(str, paths)), track_ids, track, frame, stamp, agent_types, columns, has_heading,
                      has_size, _frame_grid(lines, frame, stamp), case, benchmark)


_CACHE: dict[tuple, TrackTable | SkipScenario] = {}


def _key(paths: list[Path]) -> tuple:
    """Which files, as they are now: a file rewritten in place (other size or mtime) is parsed again."""
    parts = []
    for p in paths:
        stat = os.stat(p)
        parts.append((os.path.abspath(p), stat.st_size, stat.st_mtime_ns))
    return tuple(parts)


def load_tables(paths: list[Path]) -> TrackTable:
    """`parse_tables` once per process for the same files (cases of one recording are read one after another);
    a file that cannot be used raises the same SkipScenario for every case asking for it."""
    try:
        key = _key(paths)
    except OSError as exc:
        raise SkipScenario("missing csv", f"{exc.filename}: {exc.strerror or exc}") from exc
    cached = _CACHE.get(key)
    if cached is None:
        try:
            cached = parse_tables(paths)
        except SkipScenario as exc:
            cached = exc
        _CACHE.clear()  # one recording at a time: they can be tens of MB
        _CACHE[key] = cached
    if isinstance(cached, SkipScenario):
        raise SkipScenario(cached.reason, cached.detail)
    return cached
