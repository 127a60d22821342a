"""Lyft on generated data (`sp-convert sample lyft`): the native layout matches the real files, the map geometry
equals a direct recomputation from the .pb (pyproj for the Earth frames), links and signals follow the map, and the
scenario counts follow from the cut."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyproj
import pytest
import zarr
from reference_geometry import point_to_polyline
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.lyft.read import read_scenario
from smartpretrain.convert.lyft.road_network import MapFragment
from smartpretrain.convert.lyft.write import write_sample
from smartpretrain.convert.lyft.zarr_source import discover
from smartpretrain.convert.writer import convert_split
from smartpretrain.schema import EdgeType, PolylineType, SignalState, validate

SCENES = 3


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lyft-sample")
    zarr_path, map_path, meta_path = write_sample(root, SCENES, 7, split="train", progress=False)
    test_zarr, _, _ = write_sample(root, 2, 8, split="test", progress=False)
    return {"root": root, "zarr": zarr_path, "map": map_path, "meta": meta_path, "test": test_zarr}


def config(sample: dict[str, Path], **options) -> ConvertConfig:
    return ConvertConfig("lyft", horizon=options.pop("horizon", 250), track_filter=options.pop("tracks", "all"),
                         map_path=str(sample["map"]), **options)


def test_native_layout_matches_the_real_zarr(sample: dict[str, Path], real_data_dir: Path) -> None:
    real = real_data_dir / "lyft" / "single_scene.zarr"
    if not real.is_dir():
        pytest.skip(f"no real Lyft scene at {real}")
    for name in ("scenes", "frames", "agents", "traffic_light_faces"):
        ours = json.loads((sample["zarr"] / name / ".zarray").read_text())
        theirs = json.loads((real / name / ".zarray").read_text())
        for key in ("dtype", "chunks", "compressor", "fill_value", "filters", "order", "zarr_format"):
            assert ours[key] == theirs[key], (name, key)
    assert json.loads((sample["zarr"] / ".zattrs").read_text()) == json.loads((real / ".zattrs").read_text())


def test_scenario_counts_follow_the_cut(sample: dict[str, Path], tmp_path: Path) -> None:
    splits = discover(sample["root"])  # the dataset root: scenes/<split>.zarr
    assert sorted(splits) == ["test", "train"] and len(splits["train"]) == SCENES and len(splits["test"]) == 2
    expected = {("train", "benchmark"): 150, ("train", "scene"): 248, ("test", "benchmark"): 100,
                ("test", "scene"): 100}
    for (split, cut), steps in expected.items():
        result = convert_split(splits[split], tmp_path / split / cut, split, config(sample, cut=cut), progress=False)
        assert result.manifest["counts"]["written"] == len(splits[split]), (split, cut)
        scenario, _ = read_scenario(splits[split][0], split, config(sample, cut=cut))
        assert (scenario.num_native_steps, scenario.current_step) == (steps, 99), (split, cut)
    short = convert_split(splits["train"], tmp_path / "short", "train", config(sample, horizon=149), progress=False)
    assert short.manifest["skip_reasons"] == {"longer than horizon": SCENES}


def reference_lane_points(sample: dict[str, Path]) -> dict[int, tuple[np.ndarray, np.ndarray, list[bytes]]]:
    """Source id -> (left, right) world boundaries and lanes ahead, from the .pb through pyproj's ENU -> ECEF."""
    world_to_ecef = np.array(json.loads(sample["meta"].read_text())["world_to_ecef"])
    ecef_to_world = np.linalg.inv(world_to_ecef)
    out = {}
    for element in MapFragment.FromString(sample["map"].read_bytes()).elements:
        if element.element.WhichOneof("element") != "lane":
            continue
        lane = element.element.lane
        origin = lane.geo_frame.origin
        enu = pyproj.Transformer.from_pipeline(f"+proj=topocentric +ellps=WGS84 +lat_0={origin.lat_e7 / 1e7} "
                                               f"+lon_0={origin.lng_e7 / 1e7} +h_0=0")
        sides = []
        for boundary in (lane.left_boundary, lane.right_boundary):
            local = np.cumsum(np.stack([boundary.vertex_deltas_x_cm, boundary.vertex_deltas_y_cm,
                                        boundary.vertex_deltas_z_cm], axis=1), axis=0) / 100.0
            x, y, z = enu.transform(local[:, 0], local[:, 1], local[:, 2], direction="INVERSE")
            ecef = np.stack([x, y, z, np.ones_like(x)], axis=1)
            sides.append((ecef @ ecef_to_world.T)[:, :3])
        key = int.from_bytes(element.id.id, "big")  # the generated ids are short: their key is their integer
        out[key] = (sides[0], sides[1], [a.id for a in lane.lanes_ahead])
    return out


def dense_midline(left: np.ndarray, right: np.ndarray, n: int = 4000) -> np.ndarray:
    def at(points: np.ndarray, s: np.ndarray) -> np.ndarray:
        arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        return np.stack([np.interp(s * arc[-1], arc, points[:, d]) for d in range(3)], axis=1)

    s = np.linspace(0, 1, n)
    return 0.5 * (at(left, s) + at(right, s))


def test_map_geometry_equals_a_recomputation_from_the_pb(sample: dict[str, Path]) -> None:
    reference = reference_lane_points(sample)
    scenario, _ = read_scenario(f"{sample['zarr']}#000001", "train", config(sample))
    validate(scenario)
    world = scenario.map_points.astype(np.float64) + scenario.origin
    centerlines = np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE)
    assert len(centerlines) > 20
    for m in centerlines.tolist():
        left, right, _ = reference[int(scenario.polyline_source_id[m])]
        ours = world[scenario.polyline_offsets[m]:scenario.polyline_offsets[m + 1]]
        truth = dense_midline(left, right)
        gaps, _ = point_to_polyline(ours, truth)  # every output point on the true centreline
        assert gaps.max() < 0.06, m
        back, _ = point_to_polyline(truth[::50], ours)  # and the true centreline covered by the output
        assert back.max() < 0.06, m
        np.testing.assert_allclose(ours[[0, -1]], truth[[0, -1]], atol=0.02)
        for offset, side in ((1, left), (2, right)):  # the boundaries follow the centreline
            boundary = world[scenario.polyline_offsets[m + offset]:scenario.polyline_offsets[m + offset + 1]]
            assert point_to_polyline(boundary, side)[0].max() < 0.06


def test_lane_links_follow_lanes_ahead(sample: dict[str, Path]) -> None:
    reference = reference_lane_points(sample)
    scenario, _ = read_scenario(f"{sample['zarr']}#000000", "train", config(sample))
    source = scenario.polyline_source_id
    edges = {(int(source[a]), int(source[b]), int(t)) for (a, b), t in zip(scenario.edge_index, scenario.edge_type)}
    external = {(int(source[a]), int(k), int(t)) for a, k, t in zip(scenario.external_edge_src,
                                                                   scenario.external_edge_target_id,
                                                                   scenario.external_edge_type)}
    kept = set(source[scenario.polyline_type == PolylineType.LANE_CENTERLINE].tolist())
    successors = 0
    for lane in kept:
        for ahead in reference[lane][2]:
            target = int.from_bytes(ahead, "big")
            link = (lane, target, int(EdgeType.SUCCESSOR))
            assert link in (edges if target in kept else external)
            if target in kept:
                assert (target, lane, int(EdgeType.PREDECESSOR)) in edges
            successors += 1
    assert successors > 10
    assert sum(1 for e in edges if e[2] == EdgeType.LEFT_NEIGHBOR) > 0


def test_signals_follow_the_lit_faces(sample: dict[str, Path]) -> None:
    scenario, _ = read_scenario(f"{sample['zarr']}#000000", "train", config(sample, cut="scene"))
    assert len(scenario.signal_lane) > 0 and scenario.signal_state.shape == (250, len(scenario.signal_lane))
    assert (scenario.polyline_type[scenario.signal_lane] == PolylineType.LANE_CENTERLINE).all()
    assert scenario.has_traffic_control[scenario.signal_lane].all()
    root = zarr.open_group(str(sample["zarr"]), mode="r")
    frames, faces = root["frames"][:], root["traffic_light_faces"][:]
    fragment = MapFragment.FromString(sample["map"].read_bytes())
    color = {e.id.id.decode(): e.element.traffic_control_element.WhichOneof("Type") for e in fragment.elements
             if e.element.WhichOneof("element") == "traffic_control_element"}
    lane_faces = {int.from_bytes(e.id.id, "big"): [c.id.decode() for c in e.element.lane.traffic_controls]
                  for e in fragment.elements if e.element.WhichOneof("element") == "lane"}
    shown = {"signal_red_face": SignalState.STOP, "signal_yellow_face": SignalState.CAUTION,
             "signal_green_face": SignalState.GO}
    scene_frames = frames[:248]
    for s, polyline in enumerate(scenario.signal_lane.tolist()):
        controls = lane_faces[int(scenario.polyline_source_id[polyline])]
        for step in (0, 60, 99, 180, 247):
            a, b = scene_frames["traffic_light_faces_index_interval"][step]
            lit = [color[f] for f, status in zip(faces["face_id"][a:b], faces["traffic_light_face_status"][a:b])
                   if f in controls and status[0] > 0]
            assert len(lit) == 1 and scenario.signal_state[step, s] == shown[lit[0]]
    assert (scenario.signal_state[248:] == SignalState.UNKNOWN).all()


def test_sample_and_convert_on_the_command_line(tmp_path: Path, sp_convert) -> None:
    native = tmp_path / "native"
    result = sp_convert("sample", "lyft", "--out", native, "--scenarios", 1, "--seed", 2, "-q")
    assert result.exit_code == 0 and result.output.startswith("wrote 1 Lyft scenes"), result.output
    map_path = native / "semantic_map" / "semantic_map.pb"
    result = sp_convert("lyft", native, "--map", map_path, "--out", tmp_path / "shards", "-q")  # default horizon
    assert result.exit_code == 1 and "use --horizon 150 or more" in result.output, result.output
    result = sp_convert("lyft", native, "--map", map_path, "--horizon", 150, "--out", tmp_path / "shards2", "-q")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "shards2" / "lyft" / "train" / "manifest.json").is_file()
    result = sp_convert("lyft", native, "--map", map_path, "--cut", "sliding", "--out", tmp_path / "x", "-q")
    assert result.exit_code == 2 and "--cut must be one of benchmark, scene" in result.output, result.output


def test_history_does_not_depend_on_the_future(sample: dict[str, Path], tmp_path: Path) -> None:
    """The scene cut after its current frame (the challenge's test layout) converts to the same history, types,
    map and signals as the whole scene; only what the future decides (the scored set) may differ."""
    source = zarr.open_group(str(sample["zarr"]), mode="r")
    scene = source["scenes"][1]
    f0 = int(scene["frame_index_interval"][0])
    frames = source["frames"][f0:f0 + 100]
    a0, a1 = frames["agent_index_interval"][0, 0], frames["agent_index_interval"][-1, 1]
    t0, t1 = frames["traffic_light_faces_index_interval"][0, 0], frames["traffic_light_faces_index_interval"][-1, 1]
    frames["agent_index_interval"] -= a0
    frames["traffic_light_faces_index_interval"] -= t0
    scene["frame_index_interval"] = (0, 100)
    cut = zarr.open_group(str(tmp_path / "cut.zarr"), mode="w")
    cut.attrs.update(source.attrs.asdict())
    for name, rows in (("scenes", np.array([scene])), ("frames", frames), ("agents", source["agents"][a0:a1]),
                       ("traffic_light_faces", source["traffic_light_faces"][t0:t1])):
        cut.create_dataset(name, data=rows, chunks=source[name].chunks, compressor=source[name].compressor)
    full, _ = read_scenario(f"{sample['zarr']}#000001", "train", config(sample, cut="scene"))
    history, _ = read_scenario(f"{tmp_path / 'cut.zarr'}#000000", "test", config(sample, cut="scene"))
    assert history.num_native_steps == 100 and history.current_step == full.current_step == 99
    rows = [full.track_id.index(t) for t in history.track_id]
    assert sorted(history.track_id) == sorted(t for i, t in enumerate(full.track_id) if full.valid[i, :100].any())
    for name in ("position", "heading", "velocity", "size", "valid", "heading_valid", "velocity_valid"):
        np.testing.assert_array_equal(getattr(history, name)[:, :100], getattr(full, name)[rows, :100], name)
    np.testing.assert_array_equal(history.agent_type, full.agent_type[rows])
    np.testing.assert_array_equal(history.origin, full.origin)
    for name in ("map_points", "polyline_type", "polyline_source_id", "edge_index", "edge_type", "signal_lane"):
        np.testing.assert_array_equal(getattr(history, name), getattr(full, name), name)
    np.testing.assert_array_equal(history.signal_state[:100], full.signal_state[:100])
