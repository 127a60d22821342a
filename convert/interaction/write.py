"""Write simulated recordings in INTERACTION's native layouts: its lanelet2 maps and its track CSVs.

Why: the real map and recording here are one location and 120 s; demos, benches and tests need any amount, in
both layouts users have. Each location is one simulated junction (`drone.py`), its map written by lanelet2
(`osm_write.py`), its tracks in the dataset's columns, rounded as the real files are (mm positions and speeds,
mrad headings, cm sizes), frames numbered from 1 with `timestamp_ms = 100 * frame_id`:

- `--split recorded`: `maps/<scene>.osm` + `recorded_trackfiles/<scene>/vehicle_tracks_000.csv` (cars and trucks,
  ids 1, 2, ..., sorted by track then frame) and `pedestrian_tracks_000.csv` where the scene has pedestrians or
  cyclists (ids P1, P2, ..., no psi_rad/length/width columns). Each recording is as long as the cases asked for
  need under the default slicing (slicing.py), so N scenarios give N cases.
- `--split train|val`: `<split>/<scene>_<split>.csv` case files, and `test_*`: `<split>/<scene>_obs.csv`. Cases are
  cut from a recording like the benchmark's (40 frames renumbered 1..40, `case_id` from 1 in each file, written
  "1.0" as the real files do); pedestrians' psi_rad/length/width empty. Test files hold the 10 history frames of
  every track (the conditional tracks: all 40 frames of the interesting agent) and `track_to_predict` /
  `interesting_agent`:
  the multi-agent tracks mark every vehicle observed on all 40 frames, with one of them the interesting agent;
  the single-agent tracks one target and another interesting agent. Only cases with such a vehicle are written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from smartpretrain.convert.interaction.drone import Recording, simulate_recording
from smartpretrain.convert.interaction.layout import BENCHMARK_SPLITS, MAPS, RECORDED_SPLIT, RECORDINGS
from smartpretrain.convert.interaction.osm_write import write_map
from smartpretrain.convert.interaction.slicing import (
    DEFAULT_FUTURE_STEPS,
    DEFAULT_HISTORY_STEPS,
    DEFAULT_STRIDE_STEPS,
    case_starts,
)
from smartpretrain.convert.sample import scenario_seed
from smartpretrain.schema.progress import progress_bar

CASES_PER_LOCATION = 8
CASE_STEPS = DEFAULT_HISTORY_STEPS + DEFAULT_FUTURE_STEPS
DT_MS = 100
TRACK_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length",
                 "width")
PEDESTRIAN_COLUMNS = TRACK_COLUMNS[:8]
_SUFFIX = {"train": "_train", "val": "_val"}


@dataclass(frozen=True)
class Row:
    """One track state as the files hold it (map coordinates)."""

    track_id: str
    frame: int
    agent_type: str
    values: tuple[float, ...]  # x, y, vx, vy, psi, length, width (the last three NaN for pedestrians)


def scene_name(seed: int, index: int) -> str:
    return f"SIM_Intersection_{scenario_seed(seed, index) % 16**8:08x}"


def recording_rows(recording: Recording, offset: np.ndarray) -> list[Row]:
    """Every state of every track, ids as the dataset numbers them, sorted by (file, track, frame)."""
    rows: list[Row] = []
    counters = {False: 0, True: 0}
    for track in recording.tracks:
        counters[track.pedestrian_file] += 1
        track_id = f"P{counters[True]}" if track.pedestrian_file else str(counters[False])
        length, width = (math.nan, math.nan) if track.pedestrian_file else (float(track.size[0]), float(track.size[1]))
        for k in range(len(track.xy)):
            x, y = track.xy[k] + offset
            psi = math.nan if track.pedestrian_file else float(track.heading[k])
            rows.append(Row(track_id, track.first + k + 1, track.agent_type,
                            (float(x), float(y), float(track.velocity[k, 0]), float(track.velocity[k, 1]), psi,
                             length, width)))
    rows.sort(key=lambda r: (r.track_id.startswith("P"), int(r.track_id.lstrip("P")), r.frame))
    return rows


def _cells(row: Row, frame: int, pedestrian_columns: bool) -> list[str]:
    x, y, vx, vy, psi, length, width = row.values
    cells = [row.track_id, str(frame), str(frame * DT_MS), row.agent_type, f"{x:.3f}", f"{y:.3f}", f"{vx:.3f}",
             f"{vy:.3f}"]
    if not pedestrian_columns:
        cells += ["" if math.isnan(v) else f"{v:.{d}f}" for v, d in ((psi, 3), (length, 2), (width, 2))]
    return cells


def write_track_file(path: Path, rows: list[Row], pedestrian_columns: bool = False) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    header = PEDESTRIAN_COLUMNS if pedestrian_columns else TRACK_COLUMNS
    lines = [",".join(header)] + [",".join(_cells(r, r.frame, pedestrian_columns)) for r in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _location(out: Path, seed: int, index: int, num_steps: int) -> tuple[str, Recording, np.ndarray]:
    """Simulate location `index` and write its map; (scene name, recording, map offset)."""
    sim_seed = scenario_seed(seed, index)
    rng = np.random.default_rng(sim_seed ^ 0x1A7E)
    offset = rng.uniform(500.0, 1500.0, size=2)  # the real files' coordinates are ~1 km from the map origin
    recording = simulate_recording(sim_seed, num_steps)
    name = scene_name(seed, index)
    write_map(out / MAPS / f"{name}.osm", recording.net, offset)
    return name, recording, offset


def write_recordings(out: Path, num_cases: int, seed: int, progress: bool = True) -> list[Path]:
    """`num_cases` cases' worth of recordings (module doc); returns the vehicle track files."""
    written = []
    locations = max(1, math.ceil(num_cases / CASES_PER_LOCATION))
    for index in progress_bar(range(locations), desc="interaction recorded", unit="location", disable=not progress):
        cases = min(CASES_PER_LOCATION, num_cases - index * CASES_PER_LOCATION)
        frames = CASE_STEPS + (max(cases, 1) - 1) * DEFAULT_STRIDE_STEPS
        name, recording, offset = _location(out, seed, index, frames)
        rows = recording_rows(recording, offset)
        folder = out / RECORDINGS / name
        written.append(write_track_file(folder / "vehicle_tracks_000.csv", [r for r in rows if r.track_id[0] != "P"]))
        pedestrians = [r for r in rows if r.track_id[0] == "P"]
        if pedestrians:
            write_track_file(folder / "pedestrian_tracks_000.csv", pedestrians, pedestrian_columns=True)
    return written


def _case_lines(rows: list[Row], start: int, case_id: int, split: str) -> list[str]:
    """The lines of one case (frames start..start+39 renumbered 1..40), or none when no vehicle is observed on all
    of them (the benchmark's cases all have targets)."""
    window = [r for r in rows if start <= r.frame < start + CASE_STEPS]
    frames: dict[str, int] = {}
    for r in window:
        frames[r.track_id] = frames.get(r.track_id, 0) + 1
    complete = [t for t, n in frames.items() if n == CASE_STEPS and not t.startswith("P")]
    if not complete:
        return []
    test = split.startswith("test")
    interesting = complete[(case_id * 7) % len(complete)]
    if "single-agent" in split:
        others = [t for t in complete if t != interesting]
        targets = {others[case_id % len(others)] if others else interesting}
    else:
        targets = set(complete)
    lines = []
    for r in window:
        frame = r.frame - start + 1
        keep_future = "conditional" in split and r.track_id == interesting
        if test and frame > DEFAULT_HISTORY_STEPS and not keep_future:
            continue
        cells = [f"{case_id}.0", *_cells(r, frame, pedestrian_columns=False)]
        if test:
            cells += [str(int(r.track_id in targets)), str(int(r.track_id == interesting))]
        lines.append(",".join(cells))
    return lines


def write_case_files(out: Path, num_cases: int, seed: int, split: str, progress: bool = True) -> list[Path]:
    """`num_cases` benchmark cases in `out/<split>/` (module doc); returns the case files."""
    header = ["case_id", *TRACK_COLUMNS] + (["track_to_predict", "interesting_agent"] if split.startswith("test")
                                            else [])
    written: list[Path] = []
    done, index = 0, 0
    bar = progress_bar(total=num_cases, desc=f"interaction {split}", unit="case", disable=not progress)
    with bar:
        while done < num_cases:
            frames = CASE_STEPS + (CASES_PER_LOCATION - 1) * DEFAULT_STRIDE_STEPS
            name, recording, offset = _location(out, seed, index, frames)
            rows = recording_rows(recording, offset)
            lines: list[str] = []
            for start in case_starts(1, frames, CASE_STEPS, DEFAULT_STRIDE_STEPS):
                case = _case_lines(rows, start, len({ln.split(",", 1)[0] for ln in lines}) + 1, split) \
                    if done < num_cases else []
                if case:
                    lines += case
                    done += 1
                    bar.update(1)
            index += 1
            if lines:
                path = out / split / f"{name}{_SUFFIX.get(split, '_obs')}.csv"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text("\n".join([",".join(header), *lines]) + "\n", encoding="utf-8")
                written.append(path)
            if index > 10 * num_cases + 10:
                raise RuntimeError("the simulator gave no case with a fully observed vehicle")
    return written


def write_sample_set(out: Path, num_scenarios: int, seed: int, split: str, progress: bool) -> str:
    """`sp-convert sample interaction`: `recorded` or a benchmark split (module doc); returns what was written."""
    out = Path(out)
    if split == RECORDED_SPLIT:
        files = write_recordings(out, num_scenarios, seed, progress)
        return (f"wrote {num_scenarios} INTERACTION cases as {len(files)} recording(s) to {out / RECORDINGS} "
                f"(maps in {out / MAPS})")
    if split not in BENCHMARK_SPLITS:
        raise ValueError(f"unknown INTERACTION split {split!r}: {RECORDED_SPLIT} or {', '.join(BENCHMARK_SPLITS)}")
    files = write_case_files(out, num_scenarios, seed, split, progress)
    return f"wrote {num_scenarios} INTERACTION cases in {len(files)} file(s) to {out / split} (maps in {out / MAPS})"
