"""Write simulated scenes in the native Argoverse 1 layout: `<split>/data/<seq>.csv` + `maps/<city map>.xml`.

Why: the real city maps are not public, so the converter's map path can only be tested and benchmarked on maps we
write ourselves, in the same XML format as argoverse-api's (see city_map.py for the spec the parser reads).

Layout and content, as in the real files:
- CSV columns TIMESTAMP (float seconds, ~3.2e8, full precision), TRACK_ID (uuid-like; the AV is all zeros),
  OBJECT_TYPE (AV, AGENT = the scene's focal agent, OTHERS), X, Y (city metres, thousands), CITY_NAME (MIA/PIT);
  one row per valid step, sorted by TIMESTAMP; sweeps are 0.1 s apart with a few ms of jitter like the real ones.
  `test_obs` holds the 20 observed steps only.
- Scene i is simulated by `simulate_scene(scenario_seed(seed, i), num_steps=50, current_step=19)` and placed in
  a free slot of its city's 2 km grid (scenes are ~300 m across), so a city map is the union of all its scenes'
  lanes, with lane ids made unique per city, and only cropping separates them.

Several calls into one `out_dir` (other seeds, other splits) add to the same two maps: `maps/.sample_slots.json`
records which slot each written sequence occupies; a call parses the existing maps, appends the lanes of the
scenes it places in new slots (a sequence written again with the same scene keeps its slot and lanes) and
rewrites both maps. Lanes of a sequence whose CSV was later overwritten by another scene stay in the map, far
from every other scene.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
from smartpretrain.convert.argoverse1.city_map import CityMap
from smartpretrain.convert.argoverse1.map_xml import parse_city_map
from smartpretrain.convert.argoverse1.read import OBSERVED_STEPS
from smartpretrain.convert.sample import Scene, scenario_seed, simulate_scene
from smartpretrain.schema import EdgeType
from smartpretrain.schema.progress import progress_bar

__all__ = ["CITY_MAP_FILES", "MapLane", "city_map_xml", "sequence_id", "write_city_map", "write_lattice_maps",
           "write_sample", "write_sample_set"]

CITY_MAP_FILES = {"MIA": "pruned_argoverse_MIA_10316_vector_map.xml",
                  "PIT": "pruned_argoverse_PIT_10314_vector_map.xml"}
NUM_STEPS = 50
SLOT_SPACING_M = 2000.0
SLOTS_PER_ROW = 10
GRID_BASE_M = {"MIA": (1000.0, 1000.0), "PIT": (1500.0, 500.0)}
FIRST_LANE_ID = 9_600_000  # real AV1 lane ids are 7-digit integers
_EPOCH_S = 315_960_000.0  # real AV1 timestamps are ~3.1597e8 s
_SLOTS_FILE = ".sample_slots.json"
_AV_TRACK = "00000000-0000-0000-0000-000000000000"


@dataclass
class MapLane:
    """One lane segment as the XML stores it (city coordinates)."""

    lane_id: int
    centerline: np.ndarray  # [n,2] float64
    is_intersection: bool = False
    turn_direction: str = "NONE"
    has_traffic_control: bool = False
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    l_neighbor_id: int | None = None
    r_neighbor_id: int | None = None


def city_map_xml(lanes: list[MapLane]) -> str:
    """The argoverse-api vector-map XML of `lanes`: all nodes first, then one <way> per lane."""
    nodes: list[str] = []
    ways: list[str] = []
    next_node = 0
    for lane in lanes:
        refs = []
        for x, y in np.asarray(lane.centerline, dtype=np.float64)[:, :2].tolist():
            nodes.append(f' <node id="{next_node}" x="{x!r}" y="{y!r}" />\n')
            refs.append(f'  <nd ref="{next_node}" />\n')
            next_node += 1
        head = (f' <way lane_id="{lane.lane_id}">\n'
                f'  <tag k="has_traffic_control" v="{lane.has_traffic_control}" />\n'
                f'  <tag k="turn_direction" v="{lane.turn_direction}" />\n'
                f'  <tag k="is_intersection" v="{lane.is_intersection}" />\n'
                f'  <tag k="l_neighbor_id" v="{lane.l_neighbor_id}" />\n'
                f'  <tag k="r_neighbor_id" v="{lane.r_neighbor_id}" />\n')
        links = [f'  <tag k="predecessor" v="{t}" />\n' for t in lane.predecessors]
        links += [f'  <tag k="successor" v="{t}" />\n' for t in lane.successors]
        ways.append(head + "".join(refs) + "".join(links) + " </way>\n")
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<ArgoverseVectorMap>\n' + "".join(nodes) + "".join(ways)
            + "</ArgoverseVectorMap>\n")


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_city_map(path: Path, lanes: list[MapLane]) -> Path:
    """Write one city map file (atomically: a reader never sees half a map)."""
    _atomic_write(Path(path), city_map_xml(lanes))
    return Path(path)


def write_lattice_maps(maps_dir: Path, size_m: float = 5200.0, lane_m: float = 50.0, row_m: float = 100.0) -> Path:
    """Both city maps as a lattice of straight `lane_m` lanes on rows `row_m` apart over [0, size_m]^2.

    Why: real CSVs need a map to convert and the real city maps are not public; this one covers the coordinate
    range of both real cities (0-5000 m) with chained successor/predecessor links, left neighbours one row up and
    a predecessor (id 1) that no map holds, so crops have internal and external links everywhere.
    """
    per_row, rows = int(size_m // lane_m), int(size_m // row_m) + 1
    for name in CITY_MAP_FILES.values():
        lanes = []
        for row in range(rows):
            ids = [1000 + row * per_row + j for j in range(per_row)]
            for j, lane_id in enumerate(ids):
                x0 = lane_m * j
                lanes.append(MapLane(lane_id, np.stack([np.linspace(x0, x0 + lane_m, 6), np.full(6, row_m * row)], 1),
                                     predecessors=[ids[j - 1]] if j else [1], successors=ids[j + 1: j + 2],
                                     l_neighbor_id=lane_id + per_row if row < rows - 1 else None))
        write_city_map(Path(maps_dir) / name, lanes)
    return Path(maps_dir)


def lanes_of(city: CityMap) -> list[MapLane]:
    """The lanes of a parsed map, back as MapLane records (to merge new lanes into an existing file)."""
    turns = {0: "NONE", 1: "LEFT", 2: "RIGHT"}
    out = []
    for i, lane_id in enumerate(city.lane_ids.tolist()):
        lo, hi = int(city.link_offsets[i]), int(city.link_offsets[i + 1])
        types, targets = city.link_type[lo:hi].tolist(), city.link_target_id[lo:hi].tolist()
        by = {rel: [t for r, t in zip(types, targets) if r == rel] for rel in EdgeType}
        out.append(MapLane(
            lane_id=lane_id, centerline=city.centerline(i)[:, :2].copy(),
            is_intersection=bool(city.is_intersection[i]),
            turn_direction=turns.get(int(city.turn_direction[i]), "NONE"),
            has_traffic_control=bool(city.has_traffic_control[i]),
            predecessors=by[EdgeType.PREDECESSOR], successors=by[EdgeType.SUCCESSOR],
            l_neighbor_id=(by[EdgeType.LEFT_NEIGHBOR] or [None])[0],
            r_neighbor_id=(by[EdgeType.RIGHT_NEIGHBOR] or [None])[0]))
    return out


def sequence_id(seed: int, index: int) -> str:
    """The sequence id (an integer, as a string) of scenario `index` of a sample drawn with `seed`."""
    return str(1 + scenario_seed(seed, index) % 999_999_999)


def _city(scene_seed: int) -> str:
    return ("MIA", "PIT")[scene_seed % 2]


def slot_offset(city: str, slot: int) -> np.ndarray:
    """World offset [x, y] of a slot in a city's 2 km grid of scenes."""
    bx, by = GRID_BASE_M[city]
    return np.array([bx + (slot % SLOTS_PER_ROW) * SLOT_SPACING_M, by + (slot // SLOTS_PER_ROW) * SLOT_SPACING_M])


def _track_id(track_id: str, used: set[str]) -> str:
    """AV1-style uuid-like id: the scene's numeric id in the last group (the AV is all zeros)."""
    if track_id == "AV":
        return _AV_TRACK
    number = int(track_id) if track_id.isdigit() else abs(hash(track_id)) % 10**12
    while (out := f"00000000-0000-0000-0000-{number:012d}") in used:
        number += 1
    used.add(out)
    return out


def scene_lanes(scene: Scene, offset: np.ndarray, next_id: int) -> tuple[list[MapLane], int]:
    """The scene's lanes at `offset` with fresh ids from `next_id` (dangling link ids too); returns next free id."""
    remap: dict[int, int] = {}

    def new(lane_id: int) -> int:
        nonlocal next_id
        if lane_id not in remap:
            remap[lane_id] = next_id
            next_id += 1
        return remap[lane_id]

    for lane in scene.lanes:
        new(lane.lane_id)
    lanes = [MapLane(
        lane_id=new(lane.lane_id), centerline=lane.centerline[:, :2] + offset,
        is_intersection=bool(lane.is_intersection), turn_direction=lane.turn_direction,
        has_traffic_control=bool(lane.has_traffic_control),
        predecessors=[new(t) for t in lane.predecessors], successors=[new(t) for t in lane.successors],
        l_neighbor_id=None if lane.left_neighbor is None else new(lane.left_neighbor),
        r_neighbor_id=None if lane.right_neighbor is None else new(lane.right_neighbor)) for lane in scene.lanes]
    return lanes, next_id


def scene_csv(scene: Scene, scene_seed: int, city: str, offset: np.ndarray, split: str) -> pl.DataFrame:
    """The rows of one sequence CSV (valid steps only; test_obs: the observed steps), sorted by TIMESTAMP."""
    rng = np.random.default_rng(scene_seed)
    last = OBSERVED_STEPS if split == "test_obs" else scene.num_steps
    times = _EPOCH_S + (scene_seed % 4_000_000) * 0.01 + 0.1 * np.arange(last) + rng.uniform(-0.004, 0.004, last)
    used: set[str] = set()
    parts = []
    for agent in scene.agents:
        steps = np.flatnonzero(agent.valid[:last])
        if steps.size == 0:
            continue
        role = "AV" if agent.is_ego else "AGENT" if agent.is_focal else "OTHERS"
        parts.append(pl.DataFrame({
            "TIMESTAMP": times[steps], "TRACK_ID": [_track_id(agent.track_id, used)] * len(steps),
            "OBJECT_TYPE": [role] * len(steps), "X": agent.position[steps, 0] + offset[0],
            "Y": agent.position[steps, 1] + offset[1], "CITY_NAME": [city] * len(steps)}))
    return pl.concat(parts).sort(["TIMESTAMP", "TRACK_ID"])


def _load_maps(maps_dir: Path) -> tuple[dict[str, list[MapLane]], dict[str, dict[str, list[int]]], dict[str, int]]:
    slots_path = maps_dir / _SLOTS_FILE
    slots = json.loads(slots_path.read_text()) if slots_path.is_file() else {}
    lanes: dict[str, list[MapLane]] = {}
    next_ids: dict[str, int] = {}
    for city, name in CITY_MAP_FILES.items():
        slots.setdefault(city, {})
        path = maps_dir / name
        if path.is_file():
            parsed = parse_city_map(path, city)
            lanes[city] = lanes_of(parsed)
            known = np.concatenate([parsed.lane_ids, parsed.link_target_id, [FIRST_LANE_ID - 1]])
            next_ids[city] = int(known.max()) + 1
        else:
            lanes[city], next_ids[city] = [], FIRST_LANE_ID
    return lanes, slots, next_ids


def write_sample(out_dir: Path, num_scenarios: int, seed: int, *, split: str = "train",
                 progress: bool = True) -> list[Path]:
    """Simulate `num_scenarios` scenes and write their CSVs into `out_dir/<split>/data/` and the city maps into
    `out_dir/maps/` (merged with maps already there); returns the CSV paths."""
    out_dir = Path(out_dir)
    data_dir, maps_dir = out_dir / split / "data", out_dir / "maps"
    data_dir.mkdir(parents=True, exist_ok=True)
    lanes, slots, next_ids = _load_maps(maps_dir)
    paths = []
    for index in progress_bar(range(num_scenarios), desc=f"argoverse1/{split}", disable=not progress, unit="sequence"):
        scene_seed = scenario_seed(seed, index)
        seq = sequence_id(seed, index)
        city = _city(scene_seed)
        scene = simulate_scene(scene_seed, num_steps=NUM_STEPS, current_step=OBSERVED_STEPS - 1)
        entry = slots[city].get(seq)
        if entry is not None and entry[1] == scene_seed:  # the same scene again: same place, lanes already there
            slot = entry[0]
        else:
            taken = {s for s, _ in slots[city].values()}
            slot = next(i for i in range(len(taken) + 1) if i not in taken)
            slots[city][seq] = [slot, scene_seed]
            new_lanes, next_ids[city] = scene_lanes(scene, slot_offset(city, slot), next_ids[city])
            lanes[city].extend(new_lanes)
        path = data_dir / f"{seq}.csv"
        scene_csv(scene, scene_seed, city, slot_offset(city, slot), split).write_csv(path)
        paths.append(path)
    for city, name in CITY_MAP_FILES.items():
        write_city_map(maps_dir / name, lanes[city])
    _atomic_write(maps_dir / _SLOTS_FILE, json.dumps(slots, sort_keys=True))
    return paths


def write_sample_set(out: Path, num_scenarios: int, seed: int, split: str, progress: bool) -> str:
    """`sp-convert sample argoverse1`: CSVs in `out/<split>/data/`, city maps in `out/maps/`; returns what was
    written."""
    paths = write_sample(out, num_scenarios, seed, split=split, progress=progress)
    return f"wrote {len(paths)} Argoverse 1 sequences to {out / split} and city maps to {out / 'maps'}"
