"""The real Lyft scene (../shared/data/real/lyft: one scene of the release's zarr, l5kit's 40-byte mock map):
it converts, validates and streams, and every value equals the zarr's own rows read directly with zarr."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import zarr
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.lyft.read import read_scenario
from smartpretrain.convert.lyft.road_network import MapFragment
from smartpretrain.convert.lyft.zarr_source import discover
from smartpretrain.convert.writer import convert_split
from smartpretrain.schema import AgentType, TrackCategory, validate

# l5kit's agent labels (data/filter.py PERCEPTION_LABELS_TO_KEEP), written out here as the reference
AGENT_LABELS = ("CAR", "VAN", "TRAM", "BUS", "TRUCK", "EMERGENCY_VEHICLE", "OTHER_VEHICLE", "BICYCLE", "MOTORCYCLE",
                "CYCLIST", "MOTORCYCLIST", "PEDESTRIAN", "ANIMAL")


@pytest.fixture(scope="module")
def lyft_dir(real_data_dir: Path) -> Path:
    folder = real_data_dir / "lyft"
    if not (folder / "single_scene.zarr").is_dir():
        pytest.skip(f"no real Lyft scene at {folder / 'single_scene.zarr'}")
    return folder


def config(lyft_dir: Path, **options) -> ConvertConfig:
    return ConvertConfig("lyft", horizon=options.pop("horizon", 250), track_filter=options.pop("tracks", "all"),
                         map_path=str(lyft_dir / "semantic_map_mock.pb"), **options)


@pytest.fixture(scope="module")
def raw(lyft_dir: Path) -> dict[str, np.ndarray]:
    """The independent reference: the zarr's arrays read directly with zarr."""
    root = zarr.open_group(str(lyft_dir / "single_scene.zarr"), mode="r")
    out = {name: root[name][:] for name in ("scenes", "frames", "agents", "traffic_light_faces")}
    out["labels"] = list(root.attrs["labels"])
    frames = out["frames"]
    out["row_frame"] = np.concatenate([np.full(b - a, f) for f, (a, b) in enumerate(frames["agent_index_interval"])])
    return out


def reference_is_agent(raw: dict) -> np.ndarray:
    keep = [raw["labels"].index(f"PERCEPTION_LABEL_{name}") for name in AGENT_LABELS]
    return raw["agents"]["label_probabilities"][:, keep].sum(axis=1) > 0.5


def test_mock_map_parses_as_l5kit_wrote_it(lyft_dir: Path) -> None:
    data = (lyft_dir / "semantic_map_mock.pb").read_bytes()
    fragment = MapFragment.FromString(data)
    # decoded by hand from the 40 bytes: one element, a lane whose boundaries are packed sint32 deltas
    lane = fragment.elements[0].element.lane
    assert fragment.elements[0].element.WhichOneof("element") == "lane"
    assert list(lane.left_boundary.vertex_deltas_x_cm) == [1, 2, 3]
    assert list(lane.left_boundary.vertex_deltas_y_cm) == [10, 10, 10]
    assert list(lane.right_boundary.vertex_deltas_y_cm) == [30, 30, 30]
    assert fragment.SerializeToString() == data


def test_converts_validates_and_streams(lyft_dir: Path, tmp_path: Path) -> None:
    from smartpretrain.train.data.stream import ShardStream

    splits = discover(lyft_dir / "single_scene.zarr")
    assert list(splits) == ["single_scene"] and len(splits["single_scene"]) == 1  # one scene, one scenario
    for cut, steps in (("benchmark", 150), ("scene", 248)):
        out = tmp_path / cut
        result = convert_split(splits["single_scene"], out, "single_scene", config(lyft_dir, cut=cut),
                               progress=False)
        assert result.manifest["counts"] == {"found": 1, "written": 1, "skipped": 0}
        assert result.manifest["card"]["source"]["license"] == "CC BY-NC-SA 4.0"
        (scenario,) = list(ShardStream([str(out)], shuffle_buffer=1))
        validate(scenario)
        assert (scenario.num_native_steps, scenario.current_step) == (steps, 99)
        # the mock lane has no geo frame: it lies at lat/lng 0, thousands of km away, so the crop keeps nothing
        assert scenario.num_polylines == 0 and scenario.source_attributes["map_lanes"] == "0"


def test_states_equal_the_zarr_rows(lyft_dir: Path, raw: dict) -> None:
    scenario, _ = read_scenario(f"{lyft_dir / 'single_scene.zarr'}#000000", "single_scene",
                                config(lyft_dir, cut="scene"))
    frames, agents = raw["frames"], raw["agents"]
    origin = frames["ego_translation"][99]
    assert np.array_equal(scenario.origin, origin)
    ego = scenario.track_id.index("ego")
    assert scenario.is_ego[ego] and scenario.is_ego.sum() == 1
    np.testing.assert_allclose(scenario.world_position()[ego, :248, :2], frames["ego_translation"][:, :2],
                               atol=1e-3)
    yaw = np.arctan2(frames["ego_rotation"][:, 1, 0], frames["ego_rotation"][:, 0, 0])
    np.testing.assert_allclose(scenario.heading[ego, :248], yaw, atol=1e-6)
    t = frames["timestamp"] / 1e9
    speed = np.linalg.norm(np.diff(frames["ego_translation"][:, :2], axis=0), axis=1) / np.diff(t)
    np.testing.assert_allclose(np.linalg.norm(scenario.velocity[ego, 1:248], axis=1), speed, rtol=1e-4, atol=1e-3)
    assert not scenario.velocity_valid[ego, 0] and scenario.velocity_valid[ego, 1:248].all()
    is_agent = reference_is_agent(raw)
    checked = 0
    for row in np.flatnonzero(is_agent):
        a, step = scenario.track_id.index(str(int(agents["track_id"][row]))), int(raw["row_frame"][row])
        assert scenario.valid[a, step]
        np.testing.assert_allclose(scenario.position[a, step, :2], agents["centroid"][row] - origin[:2], atol=2e-3)
        np.testing.assert_allclose(scenario.heading[a, step], agents["yaw"][row], atol=1e-6)
        np.testing.assert_allclose(scenario.velocity[a, step], agents["velocity"][row], atol=1e-6)
        np.testing.assert_allclose(scenario.size[a, step], agents["extent"][row], atol=1e-6)
        checked += 1
    assert checked == int(is_agent.sum()) == int(scenario.valid[[i for i in range(scenario.num_agents)
                                                                 if i != ego]].sum())


def test_agent_types_follow_the_threshold(lyft_dir: Path, raw: dict) -> None:
    scenario, _ = read_scenario(f"{lyft_dir / 'single_scene.zarr'}#000000", "x", config(lyft_dir, cut="scene"))
    agents, is_agent = raw["agents"], reference_is_agent(raw)
    expected_types = {"PERCEPTION_LABEL_CAR": AgentType.VEHICLE, "PERCEPTION_LABEL_CYCLIST": AgentType.CYCLIST,
                      "PERCEPTION_LABEL_PEDESTRIAN": AgentType.PEDESTRIAN}
    kept_tracks = set(agents["track_id"][is_agent].tolist())
    assert set(scenario.track_id) - {"ego"} == {str(t) for t in kept_tracks}
    assert len(kept_tracks) < len(set(agents["track_id"].tolist()))  # the threshold drops most real detections
    for track in kept_tracks:  # the type from the rows up to the current frame, where the track has any
        rows = is_agent & (agents["track_id"] == track)
        if (rows & (raw["row_frame"] <= 99)).any():
            rows &= raw["row_frame"] <= 99
        label = raw["labels"][int(np.argmax(agents["label_probabilities"][rows].sum(axis=0)))]
        assert scenario.agent_type[scenario.track_id.index(str(track))] == expected_types[label], track


def reference_availability(raw: dict) -> np.ndarray:
    """l5kit's select_agents, row by row as it is written (th 0.5, yaw 30 deg, extent 1.1, 50 m from the ego)."""
    agents, frames, is_agent = raw["agents"], raw["frames"], reference_is_agent(raw)
    mask = np.zeros((len(agents), 2), dtype=np.int64)
    runs: dict[int, list[tuple[int, int]]] = defaultdict(list)

    def flush(run: list[tuple[int, int]]) -> None:
        for i, (_, row) in enumerate(run):
            mask[row] = (i, len(run) - i - 1)

    for row in range(len(agents)):
        frame, track = int(raw["row_frame"][row]), int(agents["track_id"][row])
        runs[track].append((frame, row))
        near = np.linalg.norm(frames["ego_translation"][frame, :2] - agents["centroid"][row]) < 50
        if not is_agent[row] or not near:
            flush(runs[track][:-1])
            runs[track] = []
            continue
        if len(runs[track]) > 1:
            previous_frame, previous = runs[track][-2]
            turn = abs((agents["yaw"][row] - agents["yaw"][previous] + np.pi) % (2 * np.pi) - np.pi) * 180 / np.pi
            a1 = agents["extent"][previous][0] * agents["extent"][previous][1]
            a2 = agents["extent"][row][0] * agents["extent"][row][1]
            if frame != previous_frame + 1 or turn >= 30 or a1 < 0.01 or a2 < 0.01 or max(a1, a2) / min(a1, a2) >= 1.1:
                flush(runs[track][:-1])
                runs[track] = runs[track][-1:]
    for run in runs.values():
        flush(run)
    return mask


def test_scored_agents_are_the_challenges(lyft_dir: Path, raw: dict) -> None:
    mask = reference_availability(raw)
    at_current = (raw["row_frame"] == 99) & (mask[:, 1] >= 10)
    expected = {str(int(t)) for t in raw["agents"]["track_id"][at_current]}
    assert len(expected) >= 5
    for cut in ("benchmark", "scene"):
        for tracks in ("all", "complete"):
            scenario, _ = read_scenario(f"{lyft_dir / 'single_scene.zarr'}#000000", "x",
                                        config(lyft_dir, cut=cut, tracks=tracks))
            scored = {t for t, c in zip(scenario.track_id, scenario.category) if c == TrackCategory.SCORED}
            assert scored == expected, (cut, tracks)
            if tracks == "complete":  # complete tracks, the ego and the scored agents, nothing else
                complete = scenario.valid[:, :scenario.num_native_steps].all(axis=1)
                assert (complete | scenario.is_ego | (scenario.category == TrackCategory.SCORED)).all()


def test_availability_equals_l5kits_loop_on_every_rule() -> None:
    """Rows made to break each rule (label, distance, hole, yaw, extent, tiny box): the vectorized mask equals the
    row-by-row reference above."""
    from smartpretrain.convert.lyft.agents import availability, label_table
    from smartpretrain.convert.lyft.write import AGENT_DTYPE, FRAME_DTYPE, LABELS

    rng = np.random.default_rng(4)
    rows, row_frame = [], []
    for frame in range(60):
        for track in range(1, 25):
            if rng.random() < 0.15:  # holes
                continue
            row = np.zeros((), dtype=AGENT_DTYPE)
            row["track_id"] = track
            row["centroid"] = (rng.uniform(-30, 30) if rng.random() < 0.9 else 70.0, track * 1.5)
            row["yaw"] = track * 0.1 + (0.8 if rng.random() < 0.1 else rng.normal(0, 0.05))
            row["extent"] = (4.5 * (1.2 if rng.random() < 0.08 else 1.0), 1.9 if rng.random() > 0.03 else 0.001, 1.6)
            row["label_probabilities"][LABELS.index("PERCEPTION_LABEL_CAR" if rng.random() > 0.07 else
                                                    "PERCEPTION_LABEL_UNKNOWN")] = 1.0
            rows.append(row)
            row_frame.append(frame)
    agents = np.array(rows, dtype=AGENT_DTYPE)
    frames = np.zeros(60, dtype=FRAME_DTYPE)
    raw = {"agents": agents, "frames": frames, "labels": LABELS, "row_frame": np.array(row_frame)}
    agent_labels, _ = label_table(LABELS, len(LABELS), "synthetic")
    ours = availability(raw["row_frame"], agents["track_id"], agents["centroid"], agents["yaw"], agents["extent"],
                        reference_is_agent(raw), frames["ego_translation"][:, :2])
    reference = reference_availability(raw)
    assert (ours == reference).all()
    assert 0 < (reference[:, 1] > 0).mean() < 1 and (reference == 0).all(axis=1).any()


def test_a_tracks_type_comes_from_its_history() -> None:
    from smartpretrain.convert.lyft.agents import label_table, track_types
    from smartpretrain.convert.lyft.write import LABELS

    agent_labels, types = label_table(LABELS, len(LABELS), "synthetic")
    probabilities = np.zeros((6, len(LABELS)), dtype=np.float32)
    car, pedestrian = LABELS.index("PERCEPTION_LABEL_CAR"), LABELS.index("PERCEPTION_LABEL_PEDESTRIAN")
    probabilities[[0], car] = 1.0  # track 0: a car in the history ...
    probabilities[[1, 2, 3], pedestrian] = 1.0  # ... labelled pedestrian three times after the current step
    probabilities[[4, 5], pedestrian] = 1.0  # track 1: seen after the current step only
    row_track = np.array([0, 0, 0, 0, 1, 1])
    observed = np.array([True, False, False, False, False, False])
    assert track_types(probabilities, row_track, 2, agent_labels, types, observed).tolist() == [
        AgentType.VEHICLE, AgentType.PEDESTRIAN]
