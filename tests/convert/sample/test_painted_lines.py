"""The generated WOMD maps draw road lines and road edges as the real record does: long polylines at ~0.5 m, one per
painted line (shared by the lanes beside it), never single points once the converter has read them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference_geometry import point_to_polyline
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.sample import simulate_scene
from smartpretrain.convert.sample.painted_lines import kerb_pieces, painted_lines
from smartpretrain.convert.waymo.discover import discover
from smartpretrain.convert.waymo.read import read_scenario
from smartpretrain.convert.waymo.tfrecord import read_record
from smartpretrain.convert.waymo.write import write_sample
from smartpretrain.schema import PolylineType
from waymo_open_dataset.protos import scenario_pb2


@pytest.fixture(scope="module")
def records(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    folder = tmp_path_factory.mktemp("womd-lines") / "training"
    write_sample(folder, 6, 3, progress=False)
    return discover(folder)["training"]


def _protos(items: list[str]) -> list[scenario_pb2.Scenario]:
    from smartpretrain.convert.waymo.discover import parse_item

    out = []
    for item in items:
        path, index, offset, length, _ = parse_item(item)
        out.append(scenario_pb2.Scenario.FromString(read_record(path, offset, length, index)))
    return out


def test_road_lines_and_edges_are_long_and_spaced_as_womd_s(records: list[str]) -> None:
    for proto in _protos(records):
        for feature in proto.map_features:
            kind = feature.WhichOneof("feature_data")
            if kind not in ("road_line", "road_edge"):
                continue
            xy = np.array([(p.x, p.y) for p in getattr(feature, kind).polyline])
            gaps = np.hypot(*np.diff(xy, axis=0).T)
            assert len(xy) >= 10 and gaps.max() <= 0.5 + 1e-6, (kind, feature.id, len(xy), gaps.max())


def test_every_painted_boundary_refers_to_a_line_that_runs_along_it(records: list[str]) -> None:
    for proto in _protos(records):
        features = {f.id: f for f in proto.map_features}
        lanes = [f for f in proto.map_features if f.WhichOneof("feature_data") == "lane"]
        lines = {f.id for f in proto.map_features if f.WhichOneof("feature_data") == "road_line"}
        referenced = {b.boundary_feature_id for f in lanes for b in (*f.lane.left_boundaries,
                                                                      *f.lane.right_boundaries)}
        assert referenced == lines  # no line without a lane, no lane pointing to nothing
        boundaries = sum(len(f.lane.left_boundaries) + len(f.lane.right_boundaries) for f in lanes)
        assert len(lines) < boundaries / 2  # shared between lanes and continued across segments
        shared = 0
        for lane in lanes:  # the line between two lanes of one direction is one feature, referred to by both
            for neighbour in lane.lane.right_neighbors:
                theirs = features[neighbour.feature_id].lane.left_boundaries
                if lane.lane.right_boundaries and theirs:
                    assert lane.lane.right_boundaries[0].boundary_feature_id == theirs[0].boundary_feature_id
                    shared += 1
        assert shared > 0
        for lane in lanes:
            centre = np.array([(p.x, p.y) for p in lane.lane.polyline])
            for boundary in (*lane.lane.left_boundaries, *lane.lane.right_boundaries):
                line = np.array([(p.x, p.y) for p in features[boundary.boundary_feature_id].road_line.polyline])
                distance, _ = point_to_polyline(centre, line)  # the line runs at half a lane width from the lane
                assert np.all((distance > 0.5) & (distance < 2.5)), (lane.id, distance.min(), distance.max())


def test_the_converter_reads_no_single_point_road_line(records: list[str]) -> None:
    config = ConvertConfig("waymo", track_filter="all")
    for item in records:
        scenario, _ = read_scenario(item, "training", config)
        counts = np.diff(scenario.polyline_offsets)
        for kind in (PolylineType.ROAD_LINE, PolylineType.ROAD_EDGE):
            assert (counts[scenario.polyline_type == kind] > 1).all()


def test_painted_lines_cover_each_boundary_and_kerbs_never_cross_the_road() -> None:
    for seed in range(4):
        scene = simulate_scene(seed, num_steps=11, current_step=5)
        lines, line_of = painted_lines(scene.lanes)
        for lane in scene.lanes:
            for side, bound in (("left", lane.left_boundary), ("right", lane.right_boundary)):
                if (lane.lane_id, side) not in line_of:
                    assert (lane.left_mark if side == "left" else lane.right_mark) == "NONE"
                    continue
                points, _ = lines[line_of[(lane.lane_id, side)]]
                distance, _ = point_to_polyline(bound[:, :2], points[:, :2])
                assert distance.max() < 0.02
        centres = [lane.centerline[:, :2] for lane in scene.lanes]
        for piece in kerb_pieces(scene.areas[0].outline, scene.lanes):
            assert len(piece) >= 2
            for centre in centres:  # no kerb piece comes near a lane's centre
                distance, _ = point_to_polyline(centre, piece[:, :2])
                assert distance.min() > 0.5


def test_sample_files_are_deterministic(tmp_path: Path) -> None:
    a = write_sample(tmp_path / "a", 2, 9, progress=False)
    b = write_sample(tmp_path / "b", 2, 9, progress=False)
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
