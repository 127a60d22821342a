"""Tests for the synthetic traffic simulator and the native Argoverse 2 writer.

Speed, measured on the 2-core dev box while other jobs ran (best of 3 per scene, 60 scenes, 110 steps,
~45 agents): `simulate_scene` median 19 ms, p90 24 ms on one core; `write_scenario` median 120 ms, of which
~100 ms are av2's own parquet serializer (one pandas DataFrame per track), 11 ms the map JSON and 7 ms building
the `ArgoverseScenario`. This whole file runs in ~10 s.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("av2")

from av2.datasets.motion_forecasting.data_schema import ObjectType, TrackCategory  # noqa: E402
from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet  # noqa: E402
from av2.map.map_api import ArgoverseStaticMap  # noqa: E402
from smartpretrain.convert.argoverse2.write import write_sample, write_scenario  # noqa: E402
from smartpretrain.convert.synthetic import Scene, SceneAgent, simulate_scene  # noqa: E402

REAL_AV2 = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real" / "argoverse2"
COLUMNS_16 = [
    "observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y", "heading",
    "velocity_x", "velocity_y", "scenario_id", "start_timestamp", "end_timestamp", "num_timestamps",
    "focal_track_id", "city",
]  # fmt: skip
COLUMNS_18 = [*COLUMNS_16, "map_id", "slice_id"]
LANE_KEYS = {
    "centerline", "id", "is_intersection", "lane_type", "left_lane_boundary", "left_lane_mark_type",
    "left_neighbor_id", "predecessors", "right_lane_boundary", "right_lane_mark_type", "right_neighbor_id",
    "successors",
}  # fmt: skip
MOVING_TYPES = {"vehicle", "bus", "motorcyclist"}


def _files(folder: Path) -> tuple[Path, Path]:
    sid = folder.name
    return folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"


def _focal(scene: Scene) -> SceneAgent:
    (focal,) = [a for a in scene.agents if a.is_focal]
    return focal


@pytest.fixture(scope="module")
def scenes() -> dict[int, Scene]:
    return {seed: simulate_scene(seed) for seed in range(20)}


@pytest.fixture(scope="module")
def written(scenes: dict[int, Scene], tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    root = tmp_path_factory.mktemp("av2") / "train"
    return {seed: write_scenario(scenes[seed], root) for seed in range(8)}


# ----------------------------------------------------------------------------------------------------------------
# av2 reads what the writer wrote
# ----------------------------------------------------------------------------------------------------------------


def test_av2_loads_tracks_equal_to_the_scene(scenes: dict[int, Scene], written: dict[int, Path]) -> None:
    for seed, folder in written.items():
        scene = scenes[seed]
        parquet, _ = _files(folder)
        assert folder.name == scene.scene_id
        loaded = load_argoverse_scenario_parquet(parquet)
        assert loaded.scenario_id == scene.scene_id
        assert loaded.city_name == scene.city
        assert loaded.focal_track_id == _focal(scene).track_id
        assert len(loaded.timestamps_ns) == scene.num_steps
        assert np.allclose(np.diff(loaded.timestamps_ns), scene.dt * 1e9, rtol=0, atol=1e3)
        assert 3.0e17 < loaded.timestamps_ns[0] < 3.3e17
        tracks = {t.track_id: t for t in loaded.tracks}
        assert set(tracks) == {a.track_id for a in scene.agents}
        for agent in scene.agents:
            track = tracks[agent.track_id]
            assert track.object_type == ObjectType(agent.object_type)
            assert track.category == TrackCategory(agent.category)
            steps = np.array([st.timestep for st in track.object_states])
            assert np.array_equal(steps, np.flatnonzero(agent.valid))
            pos = np.array([st.position for st in track.object_states])
            assert np.allclose(pos, agent.position[steps, :2] + scene.origin[:2], rtol=0, atol=1e-6)
            assert np.allclose([st.heading for st in track.object_states], agent.heading[steps], rtol=0, atol=1e-6)
            vel = np.array([st.velocity for st in track.object_states])
            assert np.allclose(vel, agent.velocity[steps], rtol=0, atol=1e-6)
            assert [st.observed for st in track.object_states] == [bool(t <= scene.current_step) for t in steps]


def test_av2_loads_map_equal_to_the_scene(scenes: dict[int, Scene], written: dict[int, Path]) -> None:
    for seed, folder in written.items():
        scene = scenes[seed]
        _, archive = _files(folder)
        static_map = ArgoverseStaticMap.from_json(archive)
        lanes = static_map.vector_lane_segments
        assert set(lanes) == {lane.lane_id for lane in scene.lanes}
        o = scene.origin
        for lane in scene.lanes:
            got = lanes[lane.lane_id]
            assert got.predecessors == lane.predecessors
            assert got.successors == lane.successors
            assert got.left_neighbor_id == lane.left_neighbor
            assert got.right_neighbor_id == lane.right_neighbor
            assert got.is_intersection == lane.is_intersection
            assert got.lane_type.value == lane.lane_type
            assert got.left_mark_type.value == lane.left_mark
            assert got.right_mark_type.value == lane.right_mark
            assert np.allclose(got.left_lane_boundary.xyz, lane.left_boundary + o, rtol=0, atol=0.0051)
            assert np.allclose(got.right_lane_boundary.xyz, lane.right_boundary + o, rtol=0, atol=0.0051)
        crossings = static_map.vector_pedestrian_crossings
        assert set(crossings) == {c.crosswalk_id for c in scene.crosswalks}
        for c in scene.crosswalks:
            assert np.allclose(crossings[c.crosswalk_id].edge1.xyz, c.edge1 + o, rtol=0, atol=0.0051)
            assert np.allclose(crossings[c.crosswalk_id].edge2.xyz, c.edge2 + o, rtol=0, atol=0.0051)
        areas = static_map.vector_drivable_areas
        assert set(areas) == {a.area_id for a in scene.areas}
        for a in scene.areas:  # av2 closes the polygon by repeating the first vertex
            assert np.allclose(areas[a.area_id].xyz[:-1], a.outline + o, rtol=0, atol=0.0051)
        # Links point at lanes of this map or (like real AV2 archives) at lanes outside it; neighbours are local.
        for lane in scene.lanes:
            for nb in (lane.left_neighbor, lane.right_neighbor):
                assert nb is None or nb in lanes


def test_map_archive_text_matches_the_real_layout(written: dict[int, Path]) -> None:
    for folder in written.values():
        text = _files(folder)[1].read_text(encoding="utf-8")
        data = json.loads(text)
        assert text == json.dumps(data, sort_keys=True)  # the real archives are exactly this serialization
        assert list(data) == ["drivable_areas", "lane_segments", "pedestrian_crossings"]
        for key, lane in data["lane_segments"].items():
            assert key == str(lane["id"]) and set(lane) == LANE_KEYS
            assert all(p["z"] == 0.0 for p in lane["centerline"])  # as in every real archive
            for p in lane["left_lane_boundary"] + lane["right_lane_boundary"] + lane["centerline"]:
                assert set(p) == {"x", "y", "z"}
                assert all(isinstance(v, float) and round(v, 2) == v for v in p.values())
        for key, c in data["pedestrian_crossings"].items():
            assert key == str(c["id"]) and set(c) == {"edge1", "edge2", "id"}
            assert len(c["edge1"]) == len(c["edge2"]) == 2
        for key, a in data["drivable_areas"].items():
            assert key == str(a["id"]) and set(a) == {"area_boundary", "id"}
            assert a["area_boundary"][0] != a["area_boundary"][-1]  # not closed, like the real files
    real = sorted(REAL_AV2.glob("*/*/log_map_archive_*.json"))
    if not real:
        pytest.skip(f"real AV2 samples not found under {REAL_AV2}")
    ours = json.loads(_files(next(iter(written.values())))[1].read_text(encoding="utf-8"))
    for path in real:
        ref = json.loads(path.read_text(encoding="utf-8"))
        assert list(ref) == list(ours)
        assert set(next(iter(ref["lane_segments"].values()))) == LANE_KEYS
        assert set(next(iter(ref["pedestrian_crossings"].values()))) == {"edge1", "edge2", "id"}
        assert set(next(iter(ref["drivable_areas"].values()))) == {"area_boundary", "id"}


def test_both_parquet_layouts_occur_and_match_the_real_schema(tmp_path: Path) -> None:
    folders = write_sample(tmp_path / "train", 10, seed=0, progress=False)
    assert len(folders) == 10 and all(f.parent == tmp_path / "train" for f in folders)
    schemas = [pq.read_schema(_files(f)[0]) for f in folders]
    names = [s.names for s in schemas]
    assert all(n in (COLUMNS_16, COLUMNS_18) for n in names)
    assert COLUMNS_16 in names and COLUMNS_18 in names
    real = {len(s.names): s for s in (pq.read_schema(p) for p in REAL_AV2.glob("*/*/scenario_*.parquet"))}
    if len(real) < 2:
        pytest.skip(f"real AV2 samples with 16 and 18 columns not found under {REAL_AV2}")
    for schema in schemas:
        ref = real[len(schema.names)]
        assert schema.names == ref.names
        # Same types as the real files, except the scenario time bounds: av2's serializer writes the int64
        # timestamps_ns it is given, the released files carry float64 there.
        for name in schema.names:
            if name not in ("start_timestamp", "end_timestamp"):
                assert schema.field(name).type == ref.field(name).type, name


def test_test_split_holds_history_only(scenes: dict[int, Scene], tmp_path: Path) -> None:
    for seed in (0, 1, 2):
        scene = scenes[seed]
        loaded = load_argoverse_scenario_parquet(_files(write_scenario(scene, tmp_path / "test", split="test"))[0])
        steps = [st.timestep for t in loaded.tracks for st in t.object_states]
        assert max(steps) == scene.current_step
        assert all(st.observed for t in loaded.tracks for st in t.object_states)
        assert len(loaded.timestamps_ns) == scene.num_steps  # num_timestamps keeps the full length, as in AV2
        focal = next(t for t in loaded.tracks if t.track_id == loaded.focal_track_id)
        assert [st.timestep for st in focal.object_states] == list(range(scene.current_step + 1))
        assert {t.track_id for t in loaded.tracks} == {
            a.track_id for a in scene.agents if a.valid[: scene.current_step + 1].any()
        }
    real = sorted(REAL_AV2.glob("test/*/scenario_*.parquet"))
    if not real:
        pytest.skip(f"real AV2 test sample not found under {REAL_AV2}")
    table = pq.read_table(real[0]).to_pydict()
    assert max(table["timestep"]) == 49 and set(table["num_timestamps"]) == {110}  # what the writer copies


def test_horizons_come_from_the_arguments(tmp_path: Path) -> None:
    scene = simulate_scene(5, num_steps=91, current_step=10, dt=0.1)
    assert all(a.position.shape == (91, 3) and a.valid.shape == (91,) for a in scene.agents)
    assert _focal(scene).valid.all()
    loaded = load_argoverse_scenario_parquet(_files(write_scenario(scene, tmp_path))[0])
    assert len(loaded.timestamps_ns) == 91
    assert {st.observed for t in loaded.tracks for st in t.object_states if st.timestep > 10} == {False}
    with pytest.raises(ValueError):
        simulate_scene(0, num_steps=50, current_step=50)


# ----------------------------------------------------------------------------------------------------------------
# Determinism
# ----------------------------------------------------------------------------------------------------------------


def test_same_seed_same_files_different_seed_different(tmp_path: Path) -> None:
    a = write_scenario(simulate_scene(3), tmp_path / "a")
    b = write_scenario(simulate_scene(3), tmp_path / "b")
    c = write_scenario(simulate_scene(4), tmp_path / "c")
    assert a.name == b.name != c.name
    assert _files(a)[1].read_bytes() == _files(b)[1].read_bytes()
    assert pq.read_table(_files(a)[0]).equals(pq.read_table(_files(b)[0]))
    assert _files(a)[1].read_bytes() != _files(c)[1].read_bytes()
    first = write_sample(tmp_path / "s1", 2, seed=11, progress=False)
    again = write_sample(tmp_path / "s2", 2, seed=11, progress=False)
    other = write_sample(tmp_path / "s3", 2, seed=12, progress=False)
    assert [f.name for f in first] == [f.name for f in again]
    assert not {f.name for f in first} & {f.name for f in other}


def test_simulation_is_deterministic() -> None:
    x, y = simulate_scene(9), simulate_scene(9)
    assert x.scene_id == y.scene_id and np.array_equal(x.origin, y.origin)
    assert [a.track_id for a in x.agents] == [a.track_id for a in y.agents]
    for p, q in zip(x.agents, y.agents, strict=True):
        assert np.array_equal(p.position, q.position) and np.array_equal(p.valid, q.valid)
        assert np.array_equal(p.heading, q.heading) and np.array_equal(p.velocity, q.velocity)
    for p, q in zip(x.lanes, y.lanes, strict=True):
        assert p.lane_id == q.lane_id and np.array_equal(p.centerline, q.centerline)


# ----------------------------------------------------------------------------------------------------------------
# Realism
# ----------------------------------------------------------------------------------------------------------------


def test_roles_counts_and_categories(scenes: dict[int, Scene]) -> None:
    for scene in scenes.values():
        assert 15 <= len(scene.agents) <= 60
        assert len({a.track_id for a in scene.agents}) == len(scene.agents)
        (ego,) = [a for a in scene.agents if a.is_ego]
        focal = _focal(scene)
        assert ego.track_id == "AV" and ego.valid.all() and ego.object_type == "vehicle"
        assert focal.category == 3 and focal.valid.all() and focal is not ego
        for a in scene.agents:
            ObjectType(a.object_type)
            TrackCategory(a.category)
            assert a.valid.any()
            if a.category in (1, 2, 3):  # scored / unscored / focal tracks are complete in AV2
                assert a.valid.all()
        assert not all(a.valid.all() for a in scene.agents)  # fragments enter and leave mid-scene
        assert any(a.category == 0 for a in scene.agents)


def test_velocity_is_the_derivative_of_position_and_heading_follows_motion(scenes: dict[int, Scene]) -> None:
    checked = 0
    for scene in scenes.values():
        for a in scene.agents:
            idx = np.flatnonzero(a.valid)
            if a.object_type not in MOVING_TYPES or idx.size < 3:
                continue
            p = a.position[idx, :2]
            fd = (p[2:] - p[:-2]) / (2 * scene.dt)
            assert np.abs(fd - a.velocity[idx[1:-1]]).max() < 0.1
            speed = np.hypot(a.velocity[idx, 0], a.velocity[idx, 1])
            moving = speed > 2.0
            if moving.any():
                motion = np.arctan2(a.velocity[idx, 1], a.velocity[idx, 0])[moving]
                err = np.angle(np.exp(1j * (motion - a.heading[idx][moving])))
                assert np.abs(err).max() < 0.1
                checked += 1
    assert checked > 100


def test_vehicles_stay_near_lanes(scenes: dict[int, Scene]) -> None:
    for scene in scenes.values():
        seg_a = np.concatenate([lane.centerline[:-1, :2] for lane in scene.lanes])
        seg_b = np.concatenate([lane.centerline[1:, :2] for lane in scene.lanes])
        d = seg_b - seg_a
        dd = np.maximum((d * d).sum(1), 1e-12)
        for a in scene.agents:
            if a.object_type not in MOVING_TYPES:
                continue
            p = a.position[a.valid, :2][::2]
            box = np.all((seg_a > p.min(0) - 10.0) & (seg_a < p.max(0) + 10.0), axis=1)
            sa, sd, sdd = seg_a[box], d[box], dd[box]
            t = np.clip(((p[:, None, :] - sa[None]) * sd[None]).sum(-1) / sdd[None], 0.0, 1.0)
            near = np.sqrt(((sa[None] + t[..., None] * sd[None] - p[:, None, :]) ** 2).sum(-1)).min(1)
            assert near.max() < 4.0, (scene.scene_id, a.track_id)


def test_turns_at_the_junction_are_multimodal(scenes: dict[int, Scene]) -> None:
    routes: set[str] = set()
    for scene in scenes.values():
        junction = np.concatenate([lane.centerline[:, :2] for lane in scene.lanes if lane.is_intersection])
        center = junction.mean(0)
        for a in scene.agents:
            idx = np.flatnonzero(a.valid)
            if a.object_type not in MOVING_TYPES or idx.size < 30:
                continue
            p = a.position[idx, :2]
            through = np.hypot(*(p - center).T).min() < 12.0 and np.hypot(*(p[-1] - p[0])) > 25.0
            turn = math.remainder(float(a.heading[idx[-1]] - a.heading[idx[0]]), 2 * math.pi)
            if through and abs(turn) < math.radians(20):
                routes.add("straight")
            elif through and turn > math.radians(60):
                routes.add("left")
            elif through and turn < -math.radians(60):
                routes.add("right")
    assert len(routes) >= 2, routes


def test_lane_graph_is_consistent(scenes: dict[int, Scene]) -> None:
    for scene in scenes.values():
        by_id = {lane.lane_id: lane for lane in scene.lanes}
        turns = set()
        for lane in scene.lanes:
            for s in lane.successors:
                if s in by_id:
                    assert lane.lane_id in by_id[s].predecessors
                    gap = np.hypot(*(lane.centerline[-1, :2] - by_id[s].centerline[0, :2]))
                    assert gap < 0.05
            for side, other in (("left", lane.left_neighbor), ("right", lane.right_neighbor)):
                if other is not None:
                    back = by_id[other].right_neighbor if side == "left" else by_id[other].left_neighbor
                    assert back == lane.lane_id
            spacing = np.hypot(*np.diff(lane.centerline[:, :2], axis=0).T)
            assert spacing.max() <= 2.0 + 1e-6 and spacing.min() > 0.3
            if lane.is_intersection:
                turns.add(lane.turn_direction)
        assert {"NONE", "LEFT", "RIGHT"} <= turns
        assert len(scene.crosswalks) >= 1 and len(scene.areas) >= 1
        assert np.abs(scene.origin[:2]).max() > 100.0  # world coordinates are large, like real data
