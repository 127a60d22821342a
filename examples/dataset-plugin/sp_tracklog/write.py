"""`sp-convert sample tracklog`: drives from SmartPretrain's traffic simulator, written in the tracklog format.

A drive is one simulated junction scene, cut into scenarios of SCENARIO_STEPS steps one after another (1 s of
history and 3 s of future at 10 Hz, as INTERACTION's cases); its map is the scene's lanes and crosswalks. A track
is written on the steps a tracker saw it; the test split holds the history only, as a benchmark's test split does.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
from smartpretrain.convert.sample import Scene, scenario_seed, simulate_scene

from sp_tracklog.format import COLUMNS, MAP_SUFFIX, TRACKS_SUFFIX

SCENARIO_STEPS = 40
HISTORY_STEPS = 10
SCENARIOS_PER_DRIVE = 2
DT_S = 0.1
HISTORY_ONLY_SPLITS = ("test",)


def drive_rows(scene: Scene, drive: str, scenarios: int, history_only: bool) -> list[list[object]]:
    """The CSV rows of `scenarios` consecutive scenarios of `scene` (world coordinates, rounded as a log is)."""
    rows: list[list[object]] = []
    start_s = 1_000.0 + float(scene.origin[0] % 1000.0)  # a log's clock does not start at 0
    for window in range(scenarios):
        sid = f"{drive}-{window:02d}"
        for agent in scene.agents:
            role = "ego" if agent.is_ego else "focal" if agent.is_focal else "other"
            for local in range(SCENARIO_STEPS if not history_only else HISTORY_STEPS):
                k = window * SCENARIO_STEPS + local
                if not agent.valid[k]:
                    continue
                x, y = agent.position[k, :2] + scene.origin[:2]
                rows.append([sid, agent.track_id, f"{start_s + k * DT_S:.2f}", f"{x:.2f}", f"{y:.2f}",
                             f"{agent.heading[k]:.3f}", f"{agent.velocity[k, 0]:.2f}", f"{agent.velocity[k, 1]:.2f}",
                             agent.object_type, role, int(local < HISTORY_STEPS)])
    return rows


def site_map(scene: Scene) -> dict:
    """The scene's lanes (centrelines) and crosswalks as a GeoJSON FeatureCollection in world coordinates."""
    def world(points: np.ndarray) -> list[list[float]]:
        return np.round(points + scene.origin, 2).tolist()

    features = [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": world(lane.centerline)},
                 "properties": {"kind": "lane", "id": int(lane.lane_id), "successors": list(map(int, lane.successors)),
                                "predecessors": list(map(int, lane.predecessors)),
                                "left_neighbor": lane.left_neighbor, "right_neighbor": lane.right_neighbor}}
                for lane in scene.lanes]
    for crossing in scene.crosswalks:
        ring = np.stack([crossing.edge1[0], crossing.edge1[1], crossing.edge2[1], crossing.edge2[0],
                         crossing.edge1[0]])
        features.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [world(ring)]},
                         "properties": {"kind": "crosswalk", "id": int(crossing.crosswalk_id)}})
    return {"type": "FeatureCollection", "features": features}


def write_sample(split_dir: Path, num_scenarios: int, seed: int, history_only: bool) -> list[Path]:
    """Write ceil(num_scenarios / SCENARIOS_PER_DRIVE) drives into `split_dir`; returns their CSV paths."""
    split_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for index in range(math.ceil(num_scenarios / SCENARIOS_PER_DRIVE)):
        scenarios = min(SCENARIOS_PER_DRIVE, num_scenarios - index * SCENARIOS_PER_DRIVE)
        scene = simulate_scene(scenario_seed(seed, index), num_steps=scenarios * SCENARIO_STEPS,
                               current_step=HISTORY_STEPS - 1, dt=DT_S)
        drive = f"drive{seed:02d}{index:03d}"
        path = split_dir / f"{drive}{TRACKS_SUFFIX}"
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(COLUMNS)
            writer.writerows(drive_rows(scene, drive, scenarios, history_only))
        path.with_suffix(MAP_SUFFIX).write_text(json.dumps(site_map(scene)) + "\n", encoding="utf-8")
        paths.append(path)
    return paths


def write_sample_set(out: Path, num_scenarios: int, seed: int, split: str, progress: bool) -> str:
    """The plug-in's sample writer: drives in `out/<split>/`; returns what was written."""
    paths = write_sample(Path(out) / split, num_scenarios, seed, split in HISTORY_ONLY_SPLITS)
    return f"wrote {num_scenarios} tracklog scenarios in {len(paths)} drive(s) to {Path(out) / split}"
