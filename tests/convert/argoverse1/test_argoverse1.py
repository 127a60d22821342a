"""Argoverse 1: real CSVs against an independent reading, generated XML maps against the file, bad inputs.

The real city maps are not public, so the real CSVs are converted with a generated lattice map covering both
cities' coordinate ranges, and the crop checks use maps written by `write_sample`. Every expectation here is
computed from the files directly (csv module, regex, ElementTree), not through the converter's own parser.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from smartpretrain.convert.argoverse1 import map_cache
from smartpretrain.convert.argoverse1 import map_xml as map_xml_module
from smartpretrain.convert.argoverse1.city_map import MapFormatError, map_fingerprint
from smartpretrain.convert.argoverse1.discover import discover
from smartpretrain.convert.argoverse1.map_xml import parse_city_map, parse_city_map_streaming
from smartpretrain.convert.argoverse1.read import OBSERVED_STEPS, derive_motion, read_scenario
from smartpretrain.convert.argoverse1.write import (
    CITY_MAP_FILES,
    MapLane,
    write_city_map,
    write_lattice_maps,
    write_sample,
)
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.schema import EdgeType, FieldSource, validate

RADIUS = 100.0
_RELATIONS = {"predecessor": EdgeType.PREDECESSOR, "successor": EdgeType.SUCCESSOR,
              "l_neighbor_id": EdgeType.LEFT_NEIGHBOR, "r_neighbor_id": EdgeType.RIGHT_NEIGHBOR}


def config(map_dir: Path, tracks: str = "all", radius: float = RADIUS) -> ConvertConfig:
    return ConvertConfig("argoverse1", track_filter=tracks, map_radius_m=radius, map_dir=str(map_dir),
                         map_fingerprint=map_fingerprint(map_dir))


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def xml_lanes(path: Path) -> dict[int, dict]:
    """lane id -> {bbox, links [(relation, target id)]} from a plain ElementTree parse of a map file."""
    root = ET.parse(path).getroot()
    nodes = {n.get("id"): (float(n.get("x")), float(n.get("y"))) for n in root.iter("node")}
    lanes = {}
    for way in root.iter("way"):
        xy = np.array([nodes[nd.get("ref")] for nd in way.iter("nd")])
        links = [(_RELATIONS[t.get("k")], int(t.get("v"))) for t in way.iter("tag")
                 if t.get("k") in _RELATIONS and t.get("v") != "None"]
        lanes[int(way.get("lane_id"))] = {"bbox": (*xy.min(axis=0), *xy.max(axis=0)), "links": links}
    return lanes


def box_distance(bbox: tuple, xy: np.ndarray) -> float:
    dx = np.maximum(np.maximum(bbox[0] - xy[:, 0], xy[:, 0] - bbox[2]), 0)
    dy = np.maximum(np.maximum(bbox[1] - xy[:, 1], xy[:, 1] - bbox[3]), 0)
    return float(np.hypot(dx, dy).min())


# ---------------------------------------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_csvs(real_data_dir: Path) -> list[Path]:
    data = real_data_dir / "argoverse1" / "train" / "data"
    files = sorted(data.glob("*.csv")) if data.is_dir() else []
    if not files:
        pytest.skip(f"no real Argoverse 1 CSVs under {data}")
    return files


@pytest.fixture(scope="module")
def lattice_maps(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_lattice_maps(tmp_path_factory.mktemp("av1-lattice-maps"))


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("av1-sample")
    write_sample(root, 8, seed=11, progress=False)
    return root


# ---------------------------------------------------------------------------------------------------------------
# discovery
# ---------------------------------------------------------------------------------------------------------------


def test_discover_layouts(sample: Path, tmp_path: Path) -> None:
    files = sorted(str(p) for p in (sample / "train" / "data").glob("*.csv"))
    assert discover(sample / "train") == {"train": files}  # split folder with data/
    assert discover(sample / "train" / "data") == {"train": files}  # the data/ folder itself
    assert discover(sample) == {"train": files}  # folder of split folders (maps/ is not a split)
    assert discover(sample / "train", "val") == {"val": files}
    with pytest.raises(ValueError, match="single split"):
        discover(sample, "val")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no Argoverse 1 sequences"):
        discover(tmp_path / "empty")


# ---------------------------------------------------------------------------------------------------------------
# real CSVs
# ---------------------------------------------------------------------------------------------------------------


def test_real_csvs_match_an_independent_reading(real_csvs: list[Path], lattice_maps: Path) -> None:
    cfg = config(lattice_maps)
    checked_headings = 0
    for path in real_csvs:
        rows = read_rows(path)
        times = sorted({float(r["TIMESTAMP"]) for r in rows})
        step_of = {t: k for k, t in enumerate(times)}
        tracks: dict[str, dict[int, tuple[float, float]]] = defaultdict(dict)
        roles = {}
        for r in rows:
            tracks[r["TRACK_ID"]][step_of[float(r["TIMESTAMP"])]] = (float(r["X"]), float(r["Y"]))
            roles[r["TRACK_ID"]] = r["OBJECT_TYPE"]

        scenario, stats = read_scenario(str(path), "train", cfg)
        validate(scenario)
        assert scenario.scenario_id == path.stem and scenario.city == rows[0]["CITY_NAME"]
        assert scenario.num_native_steps == len(times) == 50 and scenario.current_step == OBSERVED_STEPS - 1
        assert sorted(scenario.track_id) == sorted(tracks) and stats.total == len(tracks)
        assert scenario.field_sources == {"position_z": FieldSource.ABSENT, "heading": FieldSource.DERIVED,
                                          "velocity": FieldSource.DERIVED, "size": FieldSource.ABSENT}
        agent = next(t for t, role in roles.items() if role == "AGENT")
        np.testing.assert_allclose(scenario.origin, [*tracks[agent][OBSERVED_STEPS - 1], 0.0])
        world = scenario.world_position()
        for a, track_id in enumerate(scenario.track_id):
            steps = sorted(tracks[track_id])
            assert np.flatnonzero(scenario.valid[a]).tolist() == steps, (path.name, track_id)
            expected = np.array([tracks[track_id][k] for k in steps])
            np.testing.assert_allclose(world[a, steps, :2], expected, atol=1e-3, rtol=0)
            assert scenario.is_ego[a] == (roles[track_id] == "AV")
            assert scenario.is_focal[a] == (roles[track_id] == "AGENT")
            pad = ~scenario.valid[a]
            assert not scenario.position[a][pad].any() and not scenario.heading[a][pad].any()
            assert not scenario.velocity[a][pad].any() and not scenario.position[a, :, 2].any()
            assert not scenario.velocity_valid[a, steps[0]]  # nothing observed before a track's first step
            for j, k in zip(steps[:-1], steps[1:]):  # causal: the backward difference to the previous observation
                d = np.subtract(tracks[track_id][k], tracks[track_id][j])
                assert scenario.velocity_valid[a, k]
                np.testing.assert_allclose(scenario.velocity[a, k], d / (times[k] - times[j]), rtol=1e-4, atol=1e-3)
                if np.hypot(*d) / (times[k] - times[j]) > 2.0:  # heading along the motion where it clearly moves
                    diff = (scenario.heading[a, k] - math.atan2(d[1], d[0]) + math.pi) % (2 * math.pi) - math.pi
                    assert abs(diff) < 1e-3 and scenario.heading_valid[a, k], (path.name, track_id, k)
                    checked_headings += 1
        assert scenario.is_ego.sum() == 1 and scenario.is_focal.sum() == 1
    assert checked_headings > 1000  # the check ran on many moving steps


def test_real_csv_with_no_lane_in_reach_gets_an_empty_map(real_csvs: list[Path], tmp_path: Path) -> None:
    for name in CITY_MAP_FILES.values():  # one lane far from every real position
        write_city_map(tmp_path / name, [MapLane(7, np.array([[-90_000.0, -90_000.0], [-89_990.0, -90_000.0]]))])
    scenario, _ = read_scenario(str(real_csvs[0]), "train", config(tmp_path))
    validate(scenario)
    assert scenario.num_polylines == 0 and scenario.num_agents > 0


def test_derive_motion_is_causal_and_says_where_it_has_no_value() -> None:
    t = np.array([0.0, 0.1, 0.25, 0.3, 0.4, 0.5])
    xy = np.zeros((4, 6, 2))
    valid = np.zeros((4, 6), dtype=bool)
    xy[0, :, 0] = 10 * t  # 10 m/s along +x, uneven timestamps: every difference is exact
    valid[0] = True
    xy[1, [0, 2, 3], 1] = [0.0, 5.0, 5.5]  # gap at step 1: the difference at step 2 spans it
    valid[1, [0, 2, 3]] = True
    xy[2, 4] = [3.0, 4.0]  # single step
    valid[2, 4] = True
    xy[3, :, 1] = [0.0, 0.01, 0.02, 0.52, 0.52, 0.52]  # still, moves along +y at step 3, then parks
    valid[3] = True
    velocity, heading, velocity_valid, heading_valid = derive_motion(xy, valid, t)
    assert velocity_valid.tolist() == [[False] + [True] * 5, [False, False, True, True, False, False],
                                       [False] * 6, [False] + [True] * 5]
    np.testing.assert_allclose(velocity[0, 1:, 0], 10.0)
    np.testing.assert_allclose(velocity[1, [2, 3], 1], [20.0, 10.0])
    np.testing.assert_allclose(heading[1, [2, 3]], math.pi / 2)
    assert heading_valid[1].tolist() == [False, False, True, True, False, False]
    # never moved before step 3: no heading there (not the future's); after it parks, the past heading is held
    assert heading_valid[3].tolist() == [False, False, False, True, True, True]
    np.testing.assert_allclose(heading[3, 3:], math.pi / 2)
    assert not velocity[~velocity_valid].any() and not heading[~heading_valid].any()
    assert not velocity[2].any() and not heading[2].any()
    # causality: cutting the steps after k changes nothing at steps <= k
    for k in range(6):
        cut = derive_motion(xy[:, :k + 1], valid[:, :k + 1], t[:k + 1])
        for full, part in zip((velocity, heading, velocity_valid, heading_valid), cut):
            np.testing.assert_array_equal(full[:, :k + 1], part)


def test_real_csv_cut_to_its_observed_steps_converts_to_the_same_history(real_csvs: list[Path], lattice_maps: Path,
                                                                         tmp_path: Path) -> None:
    """The test_obs layout (the first 20 timestamps) against the full 50-step file: every array a model may read
    as history, and the map, must be equal; otherwise the future leaks into train/val samples."""
    cfg = config(lattice_maps)
    history_arrays = ("position", "heading", "velocity", "valid", "heading_valid", "velocity_valid")
    compared = 0
    for path in real_csvs:
        rows = read_rows(path)
        times = sorted({r["TIMESTAMP"] for r in rows}, key=float)[:OBSERVED_STEPS]
        cut = tmp_path / path.name
        with open(cut, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(r for r in rows if r["TIMESTAMP"] in set(times))
        full, _ = read_scenario(str(path), "train", cfg)
        obs, _ = read_scenario(str(cut), "test", cfg)
        assert obs.num_native_steps == OBSERVED_STEPS and obs.current_step == full.current_step
        np.testing.assert_array_equal(obs.origin, full.origin)
        row = {tid: i for i, tid in enumerate(full.track_id)}
        rows_full = [row[tid] for tid in obs.track_id]
        history = slice(0, full.current_step + 1)
        assert set(full.track_id) - set(obs.track_id) == {
            tid for i, tid in enumerate(full.track_id) if not full.valid[i, history].any()}
        for name in history_arrays:
            np.testing.assert_array_equal(getattr(obs, name)[:, history], getattr(full, name)[rows_full, history],
                                          err_msg=f"{path.name}: {name}")
        for name in ("map_points", "polyline_offsets", "polyline_source_id", "edge_index", "edge_type"):
            np.testing.assert_array_equal(getattr(obs, name), getattr(full, name), err_msg=f"{path.name}: {name}")
        compared += 1
    assert compared == len(real_csvs) > 0


# ---------------------------------------------------------------------------------------------------------------
# generated XML maps
# ---------------------------------------------------------------------------------------------------------------


def test_parser_matches_the_xml(sample: Path) -> None:
    for city, name in CITY_MAP_FILES.items():
        path = sample / "maps" / name
        text = path.read_text()
        expected = xml_lanes(path)
        parsed = parse_city_map(path, city)
        assert parsed.num_lanes == len(re.findall(r"<way\b", text)) == len(expected) > 0
        assert set(parsed.lane_ids.tolist()) == set(expected)
        for i, lane_id in enumerate(parsed.lane_ids.tolist()):
            lo, hi = parsed.link_offsets[i], parsed.link_offsets[i + 1]
            links = sorted(zip(parsed.link_type[lo:hi].tolist(), parsed.link_target_id[lo:hi].tolist()))
            assert links == sorted((int(r), t) for r, t in expected[lane_id]["links"])
            np.testing.assert_allclose(parsed.bbox[i], expected[lane_id]["bbox"])


def assert_same_map(a, b) -> None:
    """Every field of two parsed maps equal, arrays dtype and all."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "grid":
            for g in dataclasses.fields(x):
                assert np.array_equal(getattr(x, g.name), getattr(y, g.name)), g.name
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


def test_fast_parser_equals_the_streaming_parser(sample: Path, tmp_path: Path) -> None:
    lattice = write_lattice_maps(tmp_path / "lattice", size_m=1000.0)
    for path in [sample / "maps" / n for n in CITY_MAP_FILES.values()] + sorted(lattice.glob("*.xml")):
        assert map_xml_module._parse_fast(path.read_bytes()) is not None  # the fast path itself is tested
        assert_same_map(parse_city_map(path, "MIA"), parse_city_map_streaming(path, "MIA"))


@pytest.mark.parametrize("variant", ["attribute order", "comment", "entity", "single quotes", "nested node"])
def test_other_layouts_go_to_the_streaming_parser(tmp_path: Path, variant: str) -> None:
    way = ('<way lane_id="2"><tag k="turn_direction" v="LEFT"/><nd ref="1"/><nd ref="0"/>'
           '<tag k="successor" v="3"/></way>')
    nodes = '<node id="0" x="10.5" y="-2"/><node id="1" x="0" y="0"/>'
    if variant == "attribute order":
        nodes = nodes.replace('<node id="0" x="10.5" y="-2"/>', '<node x="10.5" id="0" y="-2"/>')
    elif variant == "comment":
        way += "<!-- a <way> that is not one -->"
    elif variant == "entity":
        way = way.replace('v="LEFT"', 'v="&#76;EFT"')
    elif variant == "single quotes":
        nodes = nodes.replace('y="-2"', "y='-2'")
    else:
        way = way.replace('<nd ref="0"/>', '<nd ref="0"/><node id="5" x="1" y="1"/>')
    path = tmp_path / "m.xml"
    path.write_text(f'<?xml version="1.0"?>\n<ArgoverseVectorMap>\n{nodes}\n{way}\n</ArgoverseVectorMap>\n')
    assert map_xml_module._parse_fast(path.read_bytes()) is None
    parsed = parse_city_map(path)
    assert_same_map(parsed, parse_city_map_streaming(path))
    assert parsed.lane_ids.tolist() == [2] and parsed.turn_direction.tolist() == [1]


_PRELOAD = """
import json, sys
from pathlib import Path
from smartpretrain.convert.argoverse1 import map_cache as m
from smartpretrain.convert.argoverse1.map_xml import parse_city_map
maps = Path(sys.argv[1])
m.preload_city_maps(maps)
out = {}
for path in sorted(maps.glob(m.MAP_GLOB)):
    got = m._CACHE[m._cache_key(path)]
    if isinstance(got, m.MapFormatError):
        out[path.name] = "error: " + str(got)
        continue
    want = parse_city_map(path, m._city_of(path))
    out[path.name] = [bool(m.np.array_equal(getattr(got, f), getattr(want, f))) for f in
                      ("lane_ids", "points", "offsets", "link_target", "bbox", "turn_direction")] + [
                      got.city == want.city, got.path == want.path,
                      bool(m.np.array_equal(got.grid.keys, want.grid.keys)), got.grid.nx == want.grid.nx]
print(json.dumps({"polars_loaded": "polars" in sys.modules, "maps": out}))
"""


def test_parallel_preload_gives_the_parsed_maps(sample: Path, tmp_path: Path) -> None:
    """The parent's preload parses cities in forked processes (in a fresh process without polars, as sp-convert)."""
    maps = tmp_path / "maps"
    shutil.copytree(sample / "maps", maps)
    (maps / "pruned_argoverse_XXX_1_vector_map.xml").write_text("<ArgoverseVectorMap><way lane_id=")
    done = subprocess.run([sys.executable, "-c", _PRELOAD, str(maps)], capture_output=True, text=True, check=True)
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert not report["polars_loaded"]
    assert set(report["maps"]) == {*CITY_MAP_FILES.values(), "pruned_argoverse_XXX_1_vector_map.xml"}
    for name in CITY_MAP_FILES.values():
        assert all(report["maps"][name]), name
    assert report["maps"]["pruned_argoverse_XXX_1_vector_map.xml"].startswith("error: ")
    assert "pruned_argoverse_XXX_1_vector_map.xml" in report["maps"]["pruned_argoverse_XXX_1_vector_map.xml"]


def test_map_bytes_round_trip(sample: Path) -> None:
    parsed = parse_city_map(sample / "maps" / CITY_MAP_FILES["PIT"], "PIT")
    assert_same_map(map_cache._map_from_bytes(map_cache._map_to_bytes(parsed)), parsed)


def test_crop_keeps_every_lane_in_reach_with_its_links(sample: Path) -> None:
    cfg = config(sample / "maps")
    lanes = {city: xml_lanes(sample / "maps" / name) for city, name in CITY_MAP_FILES.items()}
    files = sorted((sample / "train" / "data").glob("*.csv"))
    cropped = 0
    for path in files:
        rows = read_rows(path)
        xy = np.array([(float(r["X"]), float(r["Y"])) for r in rows])
        city = lanes[rows[0]["CITY_NAME"]]
        in_reach = {lid for lid, lane in city.items() if box_distance(lane["bbox"], xy) <= RADIUS}
        scenario, _ = read_scenario(str(path), "train", cfg)
        validate(scenario)
        ids = scenario.polyline_source_id.tolist()
        assert set(ids) == in_reach and len(ids) == len(in_reach)
        cropped += len(in_reach) < len(city)
        edges = {(ids[s], int(r), ids[d]) for (s, d), r in zip(scenario.edge_index.tolist(),
                                                                scenario.edge_type.tolist())}
        external = {(ids[s], int(r), int(t)) for s, r, t in zip(scenario.external_edge_src.tolist(),
                                                                 scenario.external_edge_type.tolist(),
                                                                 scenario.external_edge_target_id.tolist())}
        want_edges = {(lid, int(r), t) for lid in in_reach for r, t in city[lid]["links"] if t in in_reach}
        want_external = {(lid, int(r), t) for lid in in_reach for r, t in city[lid]["links"] if t not in in_reach}
        assert edges == want_edges and len(scenario.edge_index) == len(want_edges)
        assert external == want_external and len(scenario.external_edge_src) == len(want_external)
        assert want_edges and want_external  # both kinds occur
        assert scenario.map_id == Path(CITY_MAP_FILES[scenario.city]).stem
    assert cropped >= len(files) - 2  # only a city holding a single scene keeps its whole map


def test_cli_converts_the_sample_and_it_validates(sample: Path, tmp_path: Path, sp_convert, sp_shards) -> None:
    out = tmp_path / "shards"
    result = sp_convert("argoverse1", sample / "train", "--map-dir", sample / "maps", "--out", out,
                        "--shard-size", "3", "-q")
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "argoverse1" / "train" / "manifest.json").read_text())
    counts = manifest["counts"]
    assert counts["found"] == 8 == counts["written"] + counts["skipped"] and counts["skipped"] == 0
    assert manifest["converter"]["map_fingerprint"] == map_fingerprint(sample / "maps")
    result = sp_shards("validate", out)
    assert result.exit_code == 0, result.output


def test_two_workers_from_a_fresh_process(sample: Path, tmp_path: Path) -> None:
    """--workers 2 as a user runs it: a new process (polars' thread pool does not survive a fork of a process
    that already used it, so the in-process runner above stays on one worker)."""
    out = tmp_path / "shards"
    code = "from smartpretrain.convert.cli import app; app()"
    proc = subprocess.run([sys.executable, "-c", code, "argoverse1", str(sample / "train"), "--map-dir",
                           str(sample / "maps"), "--out", str(out), "--shard-size", "3", "--workers", "2", "-q"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((out / "argoverse1" / "train" / "manifest.json").read_text())
    assert manifest["counts"] == {"found": 8, "written": 8, "skipped": 0}


def test_test_obs_and_repeated_samples_share_the_maps(tmp_path: Path) -> None:
    first = write_sample(tmp_path, 3, seed=1, progress=False)
    maps = tmp_path / "maps"
    lanes_after_first = {c: parse_city_map(maps / n).num_lanes for c, n in CITY_MAP_FILES.items()}
    obs = write_sample(tmp_path, 3, seed=1, split="test_obs", progress=False)  # same scenes: no new lanes
    assert {c: parse_city_map(maps / n).num_lanes for c, n in CITY_MAP_FILES.items()} == lanes_after_first
    other = write_sample(tmp_path, 3, seed=2, split="val", progress=False)
    total = sum(parse_city_map(maps / n).num_lanes for n in CITY_MAP_FILES.values())
    assert total > sum(lanes_after_first.values())
    cfg = config(maps)
    for path in first + other:
        scenario, _ = read_scenario(str(path), "train", cfg)
        validate(scenario)
        assert scenario.num_native_steps == 50 and scenario.num_polylines > 20
    for path in obs:
        assert len({r["TIMESTAMP"] for r in read_rows(path)}) == OBSERVED_STEPS
        scenario, _ = read_scenario(str(path), "test_obs", cfg)
        validate(scenario)
        assert scenario.num_native_steps == OBSERVED_STEPS and scenario.current_step == OBSERVED_STEPS - 1


# ---------------------------------------------------------------------------------------------------------------
# bad inputs
# ---------------------------------------------------------------------------------------------------------------


def _rewrite(src: Path, dst: Path, edit) -> None:
    rows = read_rows(src)
    header = list(rows[0])
    rows, header = edit(rows, header)
    with open(dst, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def _set(rows: list[dict], key: str, fn) -> list[dict]:
    return [{**r, key: fn(i, r)} for i, r in enumerate(rows)]


def test_bad_csvs_are_skipped_with_their_reason(sample: Path, tmp_path: Path, sp_convert) -> None:
    good = sorted((sample / "train" / "data").glob("*.csv"))
    split = tmp_path / "bad" / "data"
    split.mkdir(parents=True)
    shutil.copy(good[0], split / "100.csv")
    shutil.copy(good[1], split / "101.csv")
    t0 = float(read_rows(good[2])[0]["TIMESTAMP"])
    cases = {
        "200": ("csv missing columns", lambda rows, h: (rows, [c for c in h if c != "Y"])),
        "201": ("non-numeric values", lambda rows, h: (_set(rows, "X", lambda i, r: "abc" if i == 300 else r["X"]),
                                                       h)),
        "202": ("no map for city", lambda rows, h: (_set(rows, "CITY_NAME", lambda i, r: "NYC"), h)),
        "203": ("timestamps not 10 Hz",  # 1 Hz: every sweep interval 10x too long
                lambda rows, h: (_set(rows, "TIMESTAMP", lambda i, r: repr(t0 + 10 * (float(r["TIMESTAMP"]) - t0))),
                                 h)),
        "204": ("no AGENT track", lambda rows, h: (_set(rows, "OBJECT_TYPE",
                                                        lambda i, r: "OTHERS" if r["OBJECT_TYPE"] == "AGENT"
                                                        else r["OBJECT_TYPE"]), h)),
        "205": ("non-finite values", lambda rows, h: (_set(rows, "Y", lambda i, r: "nan" if i == 5 else r["Y"]),
                                                      h)),
    }
    for name, (_, edit) in cases.items():
        _rewrite(good[2], split / f"{name}.csv", edit)
    (split / "206.csv").write_bytes(b"")
    (split / "207.csv").write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n")
    (split / "208.csv").write_bytes(b"TIMESTAMP,TRACK_ID\n\x00\xff\xfe,1,2,3\n\xff")
    reasons = {**{k: v[0] for k, v in cases.items()}, "206": "empty scenario", "207": "empty scenario",
               "208": "corrupt csv"}

    out = tmp_path / "out"
    result = sp_convert("argoverse1", tmp_path / "bad", "--map-dir", sample / "maps", "--out", out,
                        "--shard-size", "4", "-q")
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "argoverse1" / "bad" / "manifest.json").read_text())
    assert manifest["counts"] == {"found": 2 + len(reasons), "written": 2, "skipped": len(reasons)}
    skipped = [json.loads(line) for line in (out / "argoverse1" / "bad" / "skipped.jsonl").read_text().splitlines()]
    assert {Path(s["file"]).stem: s["reason"] for s in skipped} == reasons
    detail = next(s["detail"] for s in skipped if Path(s["file"]).stem == "201")
    assert "'abc'" in detail and "201.csv" in detail


def test_malformed_city_map_is_named(sample: Path, tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    for name in CITY_MAP_FILES.values():
        (maps / name).write_text('<ArgoverseVectorMap><node id="0" x="1" y="2" /><way lane_id="5">')
    with pytest.raises(MapFormatError, match="pruned_argoverse_MIA_10316_vector_map.xml"):
        parse_city_map(maps / CITY_MAP_FILES["MIA"])
    for name in CITY_MAP_FILES.values():
        (maps / name).write_text('<ArgoverseVectorMap><way lane_id="5"><nd ref="9" /></way></ArgoverseVectorMap>')
    with pytest.raises(MapFormatError, match="node 9"):
        parse_city_map(maps / CITY_MAP_FILES["PIT"])
    csv_path = next((sample / "train" / "data").glob("*.csv"))
    with pytest.raises(SkipScenario) as info:
        read_scenario(str(csv_path), "train", config(maps))
    assert info.value.reason == "malformed city map" and "vector_map.xml" in info.value.detail


def test_parser_tolerates_missing_tags_and_none(tmp_path: Path) -> None:
    path = tmp_path / "m.xml"
    path.write_text('<?xml version="1.0"?>\n<ArgoverseVectorMap>\n'
                    '<way lane_id="2"><nd ref="1"/><nd ref="0"/><tag k="l_neighbor_id" v="None"/>'
                    '<tag k="successor" v="3"/><tag k="successor" v="4"/></way>\n'
                    '<node id="0" x="10.5" y="-2" height="7"/><node id="1" x="0" y="0"/>\n'
                    '<way lane_id="3"><tag k="is_intersection" v="True"/><tag k="turn_direction" v="LEFT"/>'
                    '<tag k="has_traffic_control" v="True"/><nd ref="0"/></way>\n</ArgoverseVectorMap>\n')
    city = parse_city_map(path)
    assert city.lane_ids.tolist() == [2, 3]
    np.testing.assert_allclose(city.centerline(0), [[0, 0, 0], [10.5, -2, 0]])
    assert city.is_intersection.tolist() == [False, True] and city.turn_direction.tolist() == [0, 1]
    assert city.has_traffic_control.tolist() == [False, True]
    assert city.link_target_id.tolist() == [3, 4] and city.link_target.tolist() == [1, -1]
    assert city.link_type.tolist() == [EdgeType.SUCCESSOR] * 2


def test_map_fingerprint_follows_the_files(tmp_path: Path) -> None:
    empty = map_fingerprint(tmp_path)
    write_city_map(tmp_path / CITY_MAP_FILES["MIA"], [MapLane(1, np.zeros((2, 2)))])
    one = map_fingerprint(tmp_path)
    write_city_map(tmp_path / CITY_MAP_FILES["MIA"], [MapLane(1, np.ones((3, 2)))])
    assert len(one) == 16 and len({empty, one, map_fingerprint(tmp_path)}) == 3
