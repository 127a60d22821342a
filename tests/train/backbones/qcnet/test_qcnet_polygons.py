"""QCNet's map polygons against a direct reading of the schema: one lane polygon per centreline with its centreline and
linked boundary segments, two polygons per crosswalk, typed edges as the schema's lane relations reversed; the
crossings' polygons on a hand-made crossing with known answers and on the real AV2 samples against av2's own map API
(ArgoverseStaticMap's pedestrian crossings, edge1/edge2, and av2's compute_midpoint_line); the merge of radius and
typed polygon edges against brute force; and the headings of steps the schema has none for."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from av2.geometry.interpolate import compute_midpoint_line
from smartpretrain.convert.argoverse2.read import read_scenario as read_av2
from smartpretrain.convert.argoverse2.write import write_sample as write_av2
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.geometry import resample_polylines
from smartpretrain.convert.waymo.discover import discover as discover_womd
from smartpretrain.convert.waymo.read import read_scenario as read_womd
from smartpretrain.schema import EdgeType, PolylineType, Scenario
from smartpretrain.train.backbones.qcnet.encoder import _merge_typed
from smartpretrain.train.backbones.qcnet.features import _fill_headings
from smartpretrain.train.backbones.qcnet.polygons import (
    POINT_CENTERLINE,
    POINT_CROSSWALK,
    POINT_ROAD_EDGE,
    POLYGON_PEDESTRIAN,
    SIDE_CENTER,
    SIDE_LEFT,
    SIDE_RIGHT,
    map_polygons,
)


@pytest.fixture(scope="module")
def av2(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    path = write_av2(tmp_path_factory.mktemp("poly") / "train", 1, 3, progress=False)[0]
    return read_av2(path, "train", ConvertConfig("argoverse2", track_filter="all"))[0]


def test_av2_polygons_follow_the_schema(av2: Scenario) -> None:
    polygons = map_polygons(av2)
    lanes = [k for k in range(av2.num_polylines) if av2.polyline_type[k] == PolylineType.LANE_CENTERLINE]
    walks = [k for k in range(av2.num_polylines) if av2.polyline_type[k] == PolylineType.CROSSWALK]
    assert lanes and walks
    assert len(polygons.position) == len(lanes) + 2 * len(walks)  # every generated crossing has its 4 corners
    edges = [(int(a), int(b), int(t)) for (a, b), t in zip(av2.edge_index, av2.edge_type)]
    for row, k in enumerate(lanes):
        line = av2.polyline(k)[:, :2].astype(np.float64)
        np.testing.assert_allclose(polygons.position[row], line[0], atol=1e-5)
        d = line[1] - line[0]
        assert polygons.orientation[row] == pytest.approx(np.arctan2(d[1], d[0]), abs=1e-5)
        mine = polygons.point_polygon == row
        centre = mine & (polygons.point_side == SIDE_CENTER)
        assert centre.sum() == len(line) - 1 and (polygons.point_type[centre] == POINT_CENTERLINE).all()
        np.testing.assert_allclose(polygons.point_magnitude[centre], np.linalg.norm(np.diff(line, axis=0), axis=1),
                                   atol=1e-5)
        # AV2: both boundaries of every lane, every segment of each (all within 5 m of the centreline)
        bounds = [b for a, b, t in edges if a == k and t in (EdgeType.LEFT_BOUNDARY, EdgeType.RIGHT_BOUNDARY)]
        assert len(bounds) == 2
        assert (mine & ~centre).sum() == sum(len(av2.polyline(b)) - 1 for b in bounds)
        types = {int(av2.mark_type[b]) for b in bounds}
        assert set(polygons.point_type[mine & ~centre].tolist()) == types
    for i in range(len(walks)):  # every forward walk after the lanes, then every backward one (crossings below)
        forward, backward = len(lanes) + i, len(lanes) + len(walks) + i
        assert polygons.polygon_type[forward] == polygons.polygon_type[backward] == POLYGON_PEDESTRIAN
        assert set(polygons.point_type[polygons.point_polygon == forward].tolist()) == {POINT_CROSSWALK,
                                                                                      POINT_CENTERLINE}
    # typed edges: the schema's lane relations (dst is the <relation> of src), the message from dst to src
    row_of = {k: r for r, k in enumerate(lanes)}
    want = {(row_of[b], row_of[a], [EdgeType.PREDECESSOR, EdgeType.SUCCESSOR, EdgeType.LEFT_NEIGHBOR,
                                     EdgeType.RIGHT_NEIGHBOR].index(t) + 1)
            for a, b, t in edges if t <= EdgeType.RIGHT_NEIGHBOR}
    got = {(int(s), int(d), int(t)) for (s, d), t in zip(polygons.edge_index.T, polygons.edge_type)}
    assert got == want and len(want) > 10


def test_womd_boundaries_are_clipped_to_the_lane(real_data_dir: Path) -> None:
    """The real WOMD record (the generated one's road lines are single points): road lines and edges that the
    lanes' boundary links name give boundary points, each within 5 m of its lane's centreline."""
    record = real_data_dir / "waymo" / "training" / "motion_data_one_scenario.tfrecord"
    if not record.is_file():
        pytest.skip(f"no real WOMD record at {record}")
    item = discover_womd(record)["training"][0]
    womd = read_womd(item, "training", ConvertConfig("waymo", track_filter="all"))[0]
    polygons = map_polygons(womd, max_boundary_offset_m=5.0)
    boundary = polygons.point_side != SIDE_CENTER
    assert boundary.any()
    lanes = [k for k in range(womd.num_polylines)  # a one-point centreline has no direction: no polygon
             if womd.polyline_type[k] == PolylineType.LANE_CENTERLINE and len(womd.polyline(k)) > 1]
    assert set(polygons.point_type[boundary].tolist()) - {POINT_ROAD_EDGE}  # painted lines too
    assert (polygons.point_type[boundary] == POINT_ROAD_EDGE).any()
    for row, k in enumerate(lanes):
        centre = womd.polyline(k)[:, :2]
        pts = polygons.point_position[(polygons.point_polygon == row) & boundary]
        if len(pts):
            d = np.linalg.norm(pts[:, None, :] - centre[None, :, :], axis=-1).min(axis=1)
            assert (d <= 5.0 + 1e-4).all()


def test_merge_of_radius_and_typed_edges() -> None:
    radius_edges = torch.tensor([[0, 1, 2, 3], [1, 0, 3, 2]])
    typed = torch.tensor([[1, 4], [0, 0]])
    types = torch.tensor([2, 3])
    edges, kind = _merge_typed(radius_edges, typed, types, 5)
    got = {(int(a), int(b)): int(t) for (a, b), t in zip(edges.T, kind)}
    assert got == {(0, 1): 0, (1, 0): 2, (2, 3): 0, (3, 2): 0, (4, 0): 3}


def test_headings_where_the_schema_has_none() -> None:
    heading = np.array([[0.0, 0.0, 1.0, 0.0, 2.0], [0.0] * 5, [0.0] * 5])
    has = np.array([[False, False, True, False, True], [False] * 5, [False] * 5])
    valid = np.array([[True] * 5, [True] * 5, [False, True, False, True, False]])
    positions = np.zeros((3, 5, 2))
    positions[1, :, 0] = [0, 0, 1, 1, 1]  # moved once, along +x then...
    positions[1, 3:, 1] = [1, 1]  # ...along +y: the latest displacement of at least 1 mm
    out = _fill_headings(heading, has, positions, valid)
    np.testing.assert_allclose(out[0], [1.0, 1.0, 1.0, 1.0, 2.0])  # back-filled, then held
    np.testing.assert_allclose(out[1], [np.pi / 2] * 5)
    np.testing.assert_allclose(out[2], [0.0] * 5)  # never moved: no direction


# --- crossings ---------------------------------------------------------------------------------------------------

def with_map(scenario: Scenario, polylines: list[np.ndarray], kinds: list[int]) -> Scenario:
    """`scenario` with only these polylines (no edges): enough for map_polygons."""
    counts = [len(p) for p in polylines]
    m = len(polylines)
    return scenario.replace(
        map_points=np.concatenate(polylines).astype(np.float32),
        polyline_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(scenario.polyline_offsets.dtype),
        polyline_type=np.asarray(kinds, dtype=np.uint8), lane_type=np.zeros(m, np.uint8),
        mark_type=np.zeros(m, np.uint8), is_intersection=np.zeros(m, bool), polyline_source_id=np.arange(m),
        edge_index=np.zeros((0, 2), scenario.edge_index.dtype), edge_type=np.zeros(0, scenario.edge_type.dtype))


def stored_outline(edge1: np.ndarray, edge2: np.ndarray) -> np.ndarray:
    """A crossing as the AV2 converter stores it: edge1, edge2 backward, closed, resampled to 1 m."""
    outline = np.concatenate([edge1, edge2[::-1], edge1[:1]])
    points, _ = resample_polylines(outline, np.array([0, len(outline)]), 1.0)
    return points


def cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product of 2-D vectors (the first two coordinates)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def polygon_points(polygons, row: int, side: int) -> tuple[np.ndarray, np.ndarray]:
    mine = (polygons.point_polygon == row) & (polygons.point_side == side)
    return polygons.point_position[mine], polygons.point_orientation[mine]


def test_a_hand_made_crossing(av2: Scenario) -> None:
    """A trapezoid 4 m wide: edge1 (0,0) → (12,0), edge2 (0,4) → (8,4). Walking starts at (0,2) and ends at (10,2)
    (the midpoints of the edges' ends); edge2 is on the left going +x; the centre line has ⌈10/2⌉ + 1 = 6 points,
    the means of 6 points equally spaced on each edge: x = 0, 2, ..., 10 at y = 2."""
    edge1 = np.array([[0.0, 0.0, 0.0], [12.0, 0.0, 0.0]])
    edge2 = np.array([[0.0, 4.0, 0.0], [8.0, 4.0, 0.0]])
    polygons = map_polygons(with_map(av2, [stored_outline(edge1, edge2)], [PolylineType.CROSSWALK]))
    assert len(polygons.position) == 2 and (polygons.polygon_type == POLYGON_PEDESTRIAN).all()
    np.testing.assert_allclose(polygons.position, [[0.0, 2.0], [10.0, 2.0]], atol=1e-6)
    np.testing.assert_allclose(polygons.orientation, [0.0, np.pi], atol=1e-6)
    forward, backward = 0, 1
    left, left_dir = polygon_points(polygons, forward, SIDE_LEFT)
    right, right_dir = polygon_points(polygons, forward, SIDE_RIGHT)
    centre, centre_dir = polygon_points(polygons, forward, SIDE_CENTER)
    np.testing.assert_allclose(left, [[x, 4.0] for x in range(8)], atol=1e-5)  # edge2's 1 m points, last dropped
    np.testing.assert_allclose(right, [[x, 0.0] for x in range(12)], atol=1e-5)
    np.testing.assert_allclose(centre, [[x, 2.0] for x in range(0, 10, 2)], atol=1e-5)
    np.testing.assert_allclose(np.concatenate([left_dir, right_dir, centre_dir]), 0.0, atol=1e-6)
    np.testing.assert_allclose(polygons.point_magnitude[polygons.point_polygon == forward],
                               [1.0] * 20 + [2.0] * 5, atol=1e-5)
    assert (polygons.point_type[polygons.point_polygon == forward] == [POINT_CROSSWALK] * 20
            + [POINT_CENTERLINE] * 5).all()
    # walking back: edge1 reversed is now on the left, edge2 reversed on the right
    left, left_dir = polygon_points(polygons, backward, SIDE_LEFT)
    right, _ = polygon_points(polygons, backward, SIDE_RIGHT)
    centre, _ = polygon_points(polygons, backward, SIDE_CENTER)
    np.testing.assert_allclose(left, [[12.0 - x, 0.0] for x in range(12)], atol=1e-5)
    np.testing.assert_allclose(right, [[8.0 - x, 4.0] for x in range(8)], atol=1e-5)
    np.testing.assert_allclose(centre, [[10.0 - x, 2.0] for x in range(0, 10, 2)], atol=1e-5)
    np.testing.assert_allclose(np.abs(left_dir), np.pi, atol=1e-6)
    # the centre line is av2's compute_midpoint_line of the two boundaries
    midpoint = compute_midpoint_line(left_ln_boundary=edge2, right_ln_boundary=edge1, num_interp_pts=6)[0]
    np.testing.assert_allclose(midpoint[:-1, :2], polygon_points(polygons, forward, SIDE_CENTER)[0], atol=1e-5)


def test_a_crossing_without_four_corners_is_left_out(av2: Scenario) -> None:
    line = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # closed, but only two sides
    assert len(map_polygons(with_map(av2, [line], [PolylineType.CROSSWALK])).position) == 0


def test_real_av2_crossings_against_av2s_map_api(real_data_dir: Path, tmp_path: Path) -> None:
    """Every pedestrian crossing of the real AV2 maps: the two polygons from av2's own edge1/edge2 (ArgoverseStaticMap)
    and av2's compute_midpoint_line, in the scenario's frame, against map_polygons on the converted scenario."""
    from av2.map.map_api import ArgoverseStaticMap

    folders = sorted(p for p in (real_data_dir / "argoverse2" / "train").iterdir() if p.is_dir())
    if not folders:
        pytest.skip(f"no real AV2 samples under {real_data_dir / 'argoverse2' / 'train'}")
    checked = 0
    for folder in folders:
        scenario = read_av2(folder, "train", ConvertConfig("argoverse2", track_filter="all"))[0]
        crossings = ArgoverseStaticMap.from_json(next(folder.glob("log_map_archive_*.json"))
                                                 ).vector_pedestrian_crossings
        walks = [k for k in range(scenario.num_polylines) if scenario.polyline_type[k] == PolylineType.CROSSWALK]
        assert len(walks) == len(crossings) > 0
        polygons = map_polygons(scenario)
        first = len(polygons.position) - 2 * len(walks)
        for i, k in enumerate(walks):
            crossing = crossings[int(scenario.polyline_source_id[k])]
            edge1, edge2 = crossing.edge1.xyz - scenario.origin, crossing.edge2.xyz - scenario.origin
            start, end = (edge1[0] + edge2[0]) / 2, (edge1[-1] + edge2[-1]) / 2
            probe = (edge1[0] + edge1[-1]) / 2
            on_left = cross2(end - start, probe - start) > 0
            left, right = (edge1, edge2) if on_left else (edge2, edge1)
            count = int(np.ceil(np.linalg.norm(end - start) / 2.0)) + 1
            centre = compute_midpoint_line(left_ln_boundary=left, right_ln_boundary=right, num_interp_pts=count)[0]
            for row, (a, b) in ((first + i, (start, end)), (first + len(walks) + i, (end, start))):
                np.testing.assert_allclose(polygons.position[row], a[:2], atol=2e-3)
                direction = np.arctan2(*(b - a)[1::-1])
                assert abs(np.angle(np.exp(1j * (polygons.orientation[row] - direction)))) < 1e-3
            mine_left, left_dir = polygon_points(polygons, first + i, SIDE_LEFT)
            mine_right, _ = polygon_points(polygons, first + i, SIDE_RIGHT)
            mine_centre, _ = polygon_points(polygons, first + i, SIDE_CENTER)
            for points, edge in ((mine_left, left), (mine_right, right)):  # the edge's points from its start on
                np.testing.assert_allclose(points[0], edge[0, :2], atol=2e-3)
                along = edge[-1, :2] - edge[0, :2]
                offset = points - edge[0, :2]
                assert np.abs(cross2(along / np.linalg.norm(along), offset)).max() < 2e-3  # on the edge
                assert len(points) == int(np.ceil(np.linalg.norm(along) - 1e-9))  # 1 m apart, last one dropped
            assert np.abs(np.angle(np.exp(1j * (left_dir - np.arctan2(*(left[-1] - left[0])[1::-1]))))).max() < 1e-3
            np.testing.assert_allclose(mine_centre, centre[:-1, :2], atol=2e-3)
            checked += 1
    assert checked >= 2
