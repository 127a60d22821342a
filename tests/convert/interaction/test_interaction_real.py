"""The real INTERACTION map + 120 s of a real recording (../shared/data/real/interaction): converted, validated and
streamed, and compared with independent references: the CSV rows read with the csv module, the map read with
lanelet2 in the test itself, and the slicing rule recomputed from the frames."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import lanelet2
import numpy as np
import pytest
from lanelet2.io import Origin
from lanelet2.projection import UtmProjector
from reference_geometry import point_to_polyline
from smartpretrain.schema import EdgeType, MarkType, PolylineType, RoadEdgeType, TrackCategory
from smartpretrain.schema.shardset import ShardSet

SCENE = "DR_USA_Intersection_MA"


@pytest.fixture(scope="module")
def real_root(real_data_dir: Path) -> Path:
    root = real_data_dir / "interaction"
    if not (root / "maps" / f"{SCENE}.osm").is_file():
        pytest.skip(f"the real INTERACTION map and recording are not at {root} (kept outside the repository)")
    return root


@pytest.fixture(scope="module")
def csv_rows(real_root: Path) -> list[dict[str, str]]:
    with open(real_root / "recorded_trackfiles" / SCENE / "vehicle_tracks_000.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def converted(real_root: Path, tmp_path_factory: pytest.TempPathFactory, sp_convert) -> Path:
    out = tmp_path_factory.mktemp("interaction-real")
    result = sp_convert("interaction", real_root, "--out", out, "--tracks", "all", "-q")
    assert result.exit_code == 0, result.output
    return out / "interaction" / "recorded"


@pytest.fixture(scope="module")
def scenarios(converted: Path) -> list:
    (shard_set,) = ShardSet.resolve(converted)
    return [sample.scenario for sample in shard_set.iter_samples()]


def expected_starts(frames: list[int], length: int, stride: int) -> list[int]:
    """The slicing rule, written out: windows of `length` frames every `stride` frames from the first frame."""
    starts, start = [], min(frames)
    while start + length - 1 <= max(frames):
        starts.append(start)
        start += stride
    return starts


def test_the_recording_converts_validates_and_streams(converted: Path, scenarios: list, csv_rows, sp_shards) -> None:
    manifest = json.loads((converted / "manifest.json").read_text())
    starts = expected_starts([int(r["frame_id"]) for r in csv_rows], 40, 20)
    assert len(starts) == 59
    assert manifest["counts"] == {"found": 59, "written": 59, "skipped": 0}
    assert [s.source_attributes["first_frame"] for s in scenarios] == [str(s) for s in starts]
    source = manifest["card"]["source"]
    assert source["name"] == "INTERACTION Dataset" and "Zhan" in source["citation"]
    result = sp_shards("validate", converted)
    assert result.exit_code == 0 and "0 failure(s)" in result.output, result.output

    from smartpretrain.train.data.stream import ShardStream

    stream = ShardStream([str(converted)], seed=0, batch_size=1)
    streamed = [s.scenario_id for s in stream]
    assert sorted(streamed) == sorted(s.scenario_id for s in scenarios)


def test_every_state_equals_its_csv_row_after_the_origin(scenarios: list, csv_rows) -> None:
    by_key = {(r["track_id"], int(r["frame_id"])): r for r in csv_rows}
    for scenario in scenarios:
        first = int(scenario.source_attributes["first_frame"])
        in_window = {k for k in by_key if first <= k[1] < first + scenario.num_native_steps}
        seen = set()
        for a, track_id in enumerate(scenario.track_id):
            for step in np.flatnonzero(scenario.valid[a]):
                row = by_key[(track_id, first + int(step))]
                seen.add((track_id, first + int(step)))
                x, y = scenario.position[a, step, :2].astype(np.float64) + scenario.origin[:2]
                assert abs(x - float(row["x"])) < 2e-3 and abs(y - float(row["y"])) < 2e-3
                assert scenario.position[a, step, 2] == 0
                psi = math.remainder(float(row["psi_rad"]), 2 * math.pi)
                assert abs(math.remainder(float(scenario.heading[a, step]) - psi, 2 * math.pi)) < 1e-5
                assert np.allclose(scenario.velocity[a, step], [float(row["vx"]), float(row["vy"])], atol=1e-5)
                assert np.allclose(scenario.size[a, step], [float(row["length"]), float(row["width"]), 0.0],
                                   atol=1e-5)
        assert seen == in_window, scenario.scenario_id  # every row of the window, and nothing else
        assert scenario.dt == pytest.approx(0.1) and scenario.current_step == 9 and scenario.num_native_steps == 40
        assert not scenario.is_ego.any() and not scenario.is_focal.any()
        assert scenario.field_sources == {"position_z": 2, "heading": 0, "velocity": 0, "size": 0}


def test_the_scored_set_is_the_vehicles_observed_on_every_step(scenarios: list, csv_rows) -> None:
    frames = defaultdict(set)
    for row in csv_rows:
        frames[row["track_id"]].add(int(row["frame_id"]))
    for scenario in scenarios:
        first = int(scenario.source_attributes["first_frame"])
        window = set(range(first, first + 40))
        complete = {t for t, f in frames.items() if window <= f}
        assert {t for t, c in zip(scenario.track_id, scenario.category) if c == TrackCategory.SCORED} == complete


@pytest.fixture(scope="module")
def lanelet_map(real_root: Path):
    return lanelet2.io.load(str(real_root / "maps" / f"{SCENE}.osm"), UtmProjector(Origin(0, 0)))


def _xy(line) -> np.ndarray:
    return np.array([(p.x, p.y) for p in line])


def _polylines(scenario, kind: PolylineType) -> dict[int, list[np.ndarray]]:
    out: dict[int, list[np.ndarray]] = defaultdict(list)
    for k in np.flatnonzero(scenario.polyline_type == kind):
        out[int(scenario.polyline_source_id[k])].append(scenario.polyline(k)[:, :2].astype(np.float64)
                                                        + scenario.origin[:2])
    return out


def _close_to(points: np.ndarray, reference: np.ndarray, tolerance: float = 0.06) -> bool:
    """Every resampled point lies on the reference polyline (within the resampling tolerance + float32), the
    ends are the reference's ends, and no stretch of the reference is skipped."""
    distance, arc = point_to_polyline(points, reference)
    length = float(np.linalg.norm(np.diff(reference, axis=0), axis=1).sum())
    return bool(distance.max() < tolerance and np.allclose(points[[0, -1]], reference[[0, -1]], atol=2e-3)
                and np.diff(arc).max() <= 1.0 + 1e-3 and abs(arc[-1] - length) < 2e-3)


def test_lanes_and_bounds_equal_lanelet2s_own_centrelines_and_bounds(scenarios: list, lanelet_map) -> None:
    scenario = scenarios[0]
    centres = _polylines(scenario, PolylineType.LANE_CENTERLINE)
    lanelets = {ll.id: ll for ll in lanelet_map.laneletLayer}
    assert set(centres) == set(lanelets)
    for lanelet_id, (centre,) in centres.items():
        assert _close_to(centre, _xy(lanelets[lanelet_id].centerline)), lanelet_id
    index = {(int(scenario.polyline_source_id[k]), int(scenario.polyline_type[k])): k
             for k in np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE)}
    for (lanelet_id, _), k in index.items():
        bounds = {EdgeType(t): int(d) for s, d, t in zip(scenario.edge_index[:, 0], scenario.edge_index[:, 1],
                                                           scenario.edge_type) if s == k and t in (4, 5)}
        ll = lanelets[lanelet_id]
        for relation, bound in ((EdgeType.LEFT_BOUNDARY, ll.leftBound), (EdgeType.RIGHT_BOUNDARY, ll.rightBound)):
            target = bounds[relation]
            assert _close_to(scenario.polyline(target)[:, :2].astype(np.float64) + scenario.origin[:2], _xy(bound))
            kind = dict(bound.attributes)["type"]
            assert PolylineType(scenario.polyline_type[target]) == (
                PolylineType.ROAD_EDGE if kind == "curbstone" else PolylineType.LANE_BOUNDARY)


# lanelet2's tags (LinestringTagging.md) of the bounds in this map -> the schema's mark, written out by hand.
EXPECTED_MARKS = {("line_thin", "dashed", None): MarkType.DASHED_WHITE,
                  ("line_thin", "solid", None): MarkType.SOLID_WHITE,
                  ("line_thin", "solid", "yellow"): MarkType.SOLID_YELLOW,
                  ("line_thick", "solid", None): MarkType.SOLID_WHITE,
                  ("line_thick", "solid", "yellow"): MarkType.SOLID_YELLOW,
                  ("line_thick", "solid_solid", "yellow"): MarkType.DOUBLE_SOLID_YELLOW,
                  ("virtual", None, None): MarkType.NONE, ("curbstone", "low", None): MarkType.NONE}


def test_bound_marks_follow_the_lanelet2_tags(scenarios: list, lanelet_map) -> None:
    scenario = scenarios[0]
    lanelets = {ll.id: ll for ll in lanelet_map.laneletLayer}
    edges = list(zip(scenario.edge_index[:, 0].tolist(), scenario.edge_index[:, 1].tolist(),
                     scenario.edge_type.tolist()))
    checked = 0
    for src, dst, relation in edges:
        if relation not in (EdgeType.LEFT_BOUNDARY, EdgeType.RIGHT_BOUNDARY):
            continue
        ll = lanelets[int(scenario.polyline_source_id[src])]
        tags = dict((ll.leftBound if relation == EdgeType.LEFT_BOUNDARY else ll.rightBound).attributes)
        key = (tags["type"], tags.get("subtype"), tags.get("color"))
        assert MarkType(scenario.mark_type[dst]) == EXPECTED_MARKS[key], key
        if tags["type"] == "curbstone":
            assert scenario.road_edge_type[dst] == RoadEdgeType.BOUNDARY
        checked += 1
    assert checked == 2 * len(lanelets)


def test_lane_links_equal_lanelet2s_routing_graph(scenarios: list, lanelet_map) -> None:
    scenario = scenarios[0]
    rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany,
                                          lanelet2.traffic_rules.Participants.Vehicle)
    graph = lanelet2.routing.RoutingGraph(lanelet_map, rules)
    expected = set()
    for ll in lanelet_map.laneletLayer:
        expected |= {(ll.id, t.id, EdgeType.SUCCESSOR) for t in graph.following(ll)}
        expected |= {(ll.id, t.id, EdgeType.PREDECESSOR) for t in graph.previous(ll)}
        for relation, lane in ((EdgeType.LEFT_NEIGHBOR, graph.left(ll) or graph.adjacentLeft(ll)),
                               (EdgeType.RIGHT_NEIGHBOR, graph.right(ll) or graph.adjacentRight(ll))):
            if lane is not None:
                expected.add((ll.id, lane.id, relation))
    sid = scenario.polyline_source_id
    got = {(int(sid[s]), int(sid[d]), EdgeType(t)) for (s, d), t in zip(scenario.edge_index, scenario.edge_type)
           if t <= EdgeType.RIGHT_NEIGHBOR}
    assert got == expected and len(expected) == 186


def test_regulatory_elements_give_speed_limits_and_stop_signs(scenarios: list, lanelet_map) -> None:
    scenario = scenarios[0]
    lanes = np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE)
    limited = {ll.id for ll in lanelet_map.laneletLayer
               if any(dict(r.attributes).get("subtype") == "speed_limit" for r in ll.regulatoryElements)}
    for k in lanes:
        limit = scenario.speed_limit_mps[k]
        if int(scenario.polyline_source_id[k]) in limited:
            assert limit == pytest.approx(40 * 0.44704)  # the map's sign_type "40mph"
        else:
            assert math.isnan(limit)
    signs = [ls for ls in lanelet_map.lineStringLayer if dict(ls.attributes).get("subtype") == "usR1-1"]
    stops = np.flatnonzero(scenario.polyline_type == PolylineType.STOP_SIGN)
    assert sorted(int(scenario.polyline_source_id[k]) for k in stops) == sorted(ls.id for ls in signs)
    for k in stops:
        sign = next(ls for ls in signs if ls.id == scenario.polyline_source_id[k])
        assert np.allclose(scenario.polyline(k)[0, :2] + scenario.origin[:2], _xy(sign).mean(axis=0), atol=2e-3)
    yielding = {ll.id for r in lanelet_map.regulatoryElementLayer for ll in dict(r.parameters).get("yield", [])}
    controlled = {int(scenario.polyline_source_id[k]) for k in lanes if scenario.has_traffic_control[k]}
    assert controlled == yielding
    controls = scenario.edge_index[scenario.edge_type == EdgeType.CONTROLS]
    assert {int(scenario.polyline_source_id[d]) for d in controls[:, 1]} <= yielding
    assert set(controls[:, 0].tolist()) <= set(stops.tolist())


def test_other_slicing_options_give_the_rule_s_count(real_root: Path, csv_rows, tmp_path: Path, sp_convert) -> None:
    result = sp_convert("interaction", real_root, "--out", tmp_path, "--history-steps", 20, "--future-steps", 25,
                        "--stride-steps", 50, "-q")
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "interaction" / "recorded" / "manifest.json").read_text())
    starts = expected_starts([int(r["frame_id"]) for r in csv_rows], 45, 50)
    assert manifest["counts"]["written"] == len(starts) == 24
    assert manifest["converter"]["stride_steps"] == 50 and manifest["converter"]["history_steps"] == 20
    (shard_set,) = ShardSet.resolve(tmp_path / "interaction" / "recorded")
    first = next(iter(shard_set.iter_samples())).scenario
    assert (first.num_native_steps, first.current_step) == (45, 19)


def test_the_map_resampled_once_equals_the_map_builder_s(real_root: Path) -> None:
    """Each location's map is resampled once and shifted per case: exactly the generic MapBuilder's arrays."""
    from smartpretrain.convert.config import ConvertConfig
    from smartpretrain.convert.interaction.lanelet_map import parse_map

    template = parse_map(real_root / "maps" / f"{SCENE}.osm")
    for spacing, origin in ((1.0, np.array([1013.972, 1028.383, 0.0])), (0.5, np.array([950.5, 1001.25, 0.0])),
                            (1.0, np.array([1100.0, 960.0, 0.0]))):
        config = ConvertConfig("interaction", map_spacing_m=spacing)
        fast = template.build(origin, config)
        generic = template.builder().build(origin, config.map_spacing_m, config.map_tolerance_m)
        assert fast.keys() == generic.keys()
        for name, value in generic.items():
            assert fast[name].dtype == value.dtype and np.array_equal(fast[name], value, equal_nan=True), name
