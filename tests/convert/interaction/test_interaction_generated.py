"""INTERACTION on generated data (`sp-convert sample interaction`): both layouts convert and validate; the case
files' scored set is the benchmark's (read back from the CSVs with the csv module, and as `sp-train eval` picks
it); the written lanelet2 map gives back the simulator's own lane graph; pedestrians' derived headings are causal."""

from __future__ import annotations

import csv
import json
import math
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.interaction.drone import simulate_recording
from smartpretrain.convert.interaction.layout import discover
from smartpretrain.convert.interaction.read import read_scenario
from smartpretrain.convert.interaction.write import CASES_PER_LOCATION, scene_name
from smartpretrain.convert.sample import scenario_seed
from smartpretrain.schema import EdgeType, FieldSource, PolylineType, TrackCategory, validate
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.train.tasks.scoring import scored_agents

SPLITS = ("recorded", "train", "val", "test_multi-agent", "test_single-agent", "test_conditional-multi-agent",
          "test_conditional-single-agent")


@pytest.fixture(scope="module")
def native(tmp_path_factory: pytest.TempPathFactory, sp_convert) -> Path:
    root = tmp_path_factory.mktemp("interaction-native")
    for split in SPLITS:
        result = sp_convert("sample", "interaction", "--out", root, "--scenarios", 6, "--seed", 3, "--split", split,
                            "-q")
        assert result.exit_code == 0 and result.output.startswith("wrote 6 "), result.output
    return root


@pytest.fixture(scope="module")
def shards(native: Path, tmp_path_factory: pytest.TempPathFactory, sp_convert) -> Path:
    out = tmp_path_factory.mktemp("interaction-shards")
    result = sp_convert("interaction", native, "--out", out, "--tracks", "all", "-q")
    assert result.exit_code == 0, result.output
    return out / "interaction"


def scenarios_of(shards: Path, split: str) -> list:
    (shard_set,) = ShardSet.resolve(shards / split)
    return [s.scenario for s in shard_set.iter_samples()]


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_both_layouts_convert_and_validate(shards: Path, sp_shards) -> None:
    for split in SPLITS:
        manifest = json.loads((shards / split / "manifest.json").read_text())
        assert manifest["counts"] == {"found": 6, "written": 6, "skipped": 0}, (split, manifest["skip_reasons"])
    result = sp_shards("validate", shards.parent)
    assert result.exit_code == 0 and f"{6 * len(SPLITS)} scenarios in {len(SPLITS)} shard set(s)" in result.output


def test_case_counts_follow_the_slicing_rule_over_each_recording(native: Path) -> None:
    for options in ({}, {"history_steps": 5, "future_steps": 10, "stride_steps": 7}):
        items = discover(native / "recorded_trackfiles", **options)["recorded"]
        length = options.get("history_steps", 10) + options.get("future_steps", 30)
        stride = options.get("stride_steps", 20)
        expected = 0
        for vehicles in sorted((native / "recorded_trackfiles").glob("*/vehicle_tracks_000.csv")):
            frames = [int(r["frame_id"]) for p in vehicles.parent.glob("*_tracks_000.csv") for r in read_csv(p)]
            expected += len(range(min(frames), max(frames) - length + 2, stride))
        assert len(items) == expected


def _benchmark_sets(path: Path) -> dict[int, tuple[set[str], set[str]]]:
    """case id -> (track_to_predict ids, interesting ids), from the file with the csv module."""
    cases: dict[int, tuple[set[str], set[str]]] = defaultdict(lambda: (set(), set()))
    for row in read_csv(path):
        case = int(float(row["case_id"]))
        if row["track_to_predict"] == "1":
            cases[case][0].add(row["track_id"])
        if row["interesting_agent"] == "1":
            cases[case][1].add(row["track_id"])
    return cases


@pytest.mark.parametrize("split", ["test_multi-agent", "test_conditional-multi-agent", "test_single-agent",
                                   "test_conditional-single-agent"])
def test_the_scored_set_is_the_benchmark_s(shards: Path, native: Path, split: str) -> None:
    expected = {}
    for path in sorted((native / split).glob("*_obs.csv")):
        scene = path.name.removesuffix("_obs.csv")
        expected |= {f"{scene}_c{case:09d}": sets for case, sets in _benchmark_sets(path).items()}
    scenarios = scenarios_of(shards, split)
    assert {s.scenario_id for s in scenarios} == set(expected)
    for scenario in scenarios:
        targets, interesting = expected[scenario.scenario_id]
        ids = np.array(scenario.track_id)
        scored = set(ids[scored_agents(scenario, "benchmark")])
        if "single-agent" in split:  # one target: the focal agent
            assert len(targets) == 1 and set(ids[scenario.is_focal]) == targets == scored
        else:  # every target but the interesting agent, which the multi-agent metrics exclude
            assert scored == targets - interesting and not scenario.is_focal.any()
            assert set(ids[scenario.category == TrackCategory.SCORED]) == targets - interesting
        assert set(ids[scenario.is_interest]) == interesting
        assert not scenario.is_ego.any()


def test_test_files_hold_the_history_and_the_conditional_ones_the_ego_future(shards: Path) -> None:
    for split, steps in (("test_multi-agent", 10), ("test_conditional-multi-agent", 40)):
        for scenario in scenarios_of(shards, split):
            assert (scenario.num_native_steps, scenario.current_step) == (steps, 9)
            future = scenario.valid[:, 10:].any(axis=1)
            assert future.sum() == (steps == 40) * 1 and (not future.any() or scenario.is_interest[future].all())


def test_train_cases_score_the_vehicles_observed_on_every_step(shards: Path, native: Path) -> None:
    for split in ("train", "val"):
        rows = [r for p in sorted((native / split).glob("*.csv")) for r in read_csv(p)]
        frames: dict[tuple[str, int, str], set[int]] = defaultdict(set)
        for r in rows:
            frames[(r["case_id"], 0, r["track_id"])].add(int(r["frame_id"]))
        for scenario in scenarios_of(shards, split):
            case = f"{scenario.source_attributes['case_id']}.0"
            complete = {t for (c, _, t), f in frames.items() if c == case and len(f) == 40 and not t.startswith("P")}
            ids = np.array(scenario.track_id)
            assert set(ids[scenario.category == TrackCategory.SCORED]) == complete and complete
            assert scenario.source_attributes["scored_set"] == "vehicles observed on every step"


def test_the_written_map_gives_back_the_simulator_s_lane_graph(shards: Path) -> None:
    """lanelet2's routing graph of the OSM the writer wrote links the lanes exactly as the simulator did, and its
    centrelines run along the simulator's (the writer and reader round trip through lanelet2)."""
    scenario = scenarios_of(shards, "recorded")[0]
    net = simulate_recording(scenario_seed(3, 0), 2).net  # the same junction: the network comes first
    assert scenario.source_attributes["scene"] == scene_name(3, 0)
    centres = np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE)
    assert len(centres) == len(net.lanes)
    lane_of = {int(k): lane.lane_id for k, lane in zip(centres, net.lanes)}  # lanelets are written in lane order
    edges = {(lane_of[int(s)], lane_of[int(d)], EdgeType(t)) for (s, d), t in
             zip(scenario.edge_index, scenario.edge_type) if t <= EdgeType.RIGHT_NEIGHBOR}
    ids = set(lane_of.values())
    expected = set()
    for lane in net.lanes:
        expected |= {(lane.lane_id, s, EdgeType.SUCCESSOR) for s in lane.successors if s in ids}
        expected |= {(lane.lane_id, p, EdgeType.PREDECESSOR) for p in lane.predecessors if p in ids}
        for relation, other in ((EdgeType.LEFT_NEIGHBOR, lane.left_neighbor),
                                (EdgeType.RIGHT_NEIGHBOR, lane.right_neighbor)):
            if other is not None and other in ids:
                expected.add((lane.lane_id, other, relation))
    assert edges == expected
    offset = scenario.origin[:2]
    for k, lane in zip(centres, net.lanes):
        ours = scenario.polyline(k)[:, :2].astype(np.float64) + offset
        theirs = lane.centerline[:, :2]
        shift = ours[0] - theirs[0]  # the map offset the writer added
        assert np.abs(ours[[0, -1]] - shift - theirs[[0, -1]]).max() < 0.05


def test_pedestrian_headings_are_derived_from_the_past_only(shards: Path, native: Path) -> None:
    rows = [r for p in sorted((native / "recorded_trackfiles").glob("*/pedestrian_tracks_000.csv"))
            for r in read_csv(p)]
    assert rows, "the sample has no pedestrian file"
    velocity = {(r["track_id"], int(r["frame_id"])): (float(r["vx"]), float(r["vy"])) for r in rows}
    checked = 0
    for scenario in scenarios_of(shards, "recorded"):
        first = int(scenario.source_attributes["first_frame"])
        assert scenario.field_sources["heading"] == FieldSource.DERIVED
        for a, track_id in enumerate(scenario.track_id):
            if not track_id.startswith("P"):
                continue
            last = None
            for step in range(scenario.num_native_steps):
                v = velocity.get((track_id, first + step))
                if v is not None and math.hypot(*v) >= 0.5:
                    last = math.atan2(v[1], v[0])
                if not scenario.valid[a, step]:
                    continue
                assert scenario.heading_valid[a, step] == (last is not None)
                if last is not None:
                    assert abs(math.remainder(float(scenario.heading[a, step]) - last, 2 * math.pi)) < 1e-5
                checked += 1
    assert checked > 0
    assert int(scenarios_of(shards, "recorded")[0].source_attributes["derived_heading_tracks"]) >= 0


def test_recordings_give_as_many_cases_as_asked(native: Path) -> None:
    items = discover(native, "recorded")["recorded"]
    assert len(items) == 6 <= CASES_PER_LOCATION
    scenario, _ = read_scenario(items[0], "recorded", ConvertConfig("interaction", track_filter="all"))
    validate(scenario)
    assert scenario.num_native_steps == 40 and scenario.city == scenario.map_id == scene_name(3, 0)


def test_a_case_cut_after_its_current_step_converts_to_the_same_history(native: Path, tmp_path: Path) -> None:
    """The test files' layout (history only) gives every case the same history, origin and map as the full case:
    the derived pedestrian headings and the origin read nothing after the current step."""
    from test_history_is_causal import HISTORY_ARRAYS, MAP_ARRAYS

    full_root, cut_root = tmp_path / "full", tmp_path / "cut"
    for root in (full_root, cut_root):
        shutil.copytree(native / "maps", root / "maps")
        (root / "val").mkdir()
    for path in sorted((native / "train").glob("*_train.csv")):
        lines = path.read_text().splitlines()
        header = lines[0].split(",")
        case, track, frame = (header.index(c) for c in ("case_id", "track_id", "frame_id"))
        rows = [line.split(",") for line in lines[1:]]
        first_of_case = {}
        for row in rows:
            first_of_case.setdefault(row[case], row[track])
        # The first track of every case leaves after frame 20: observed at the current step, not scored.
        rows = [r for r in rows if not (r[track] == first_of_case[r[case]] and int(r[frame]) > 20)]
        name = path.name.replace("_train", "_val")
        (full_root / "val" / name).write_text("\n".join([lines[0], *map(",".join, rows)]) + "\n")
        kept = [",".join(r) for r in rows if int(r[frame]) <= 10]
        (cut_root / "val" / name).write_text("\n".join([lines[0], *kept]) + "\n")
    config = ConvertConfig("interaction", track_filter="all")
    full_items, cut_items = discover(full_root / "val")["val"], discover(cut_root / "val")["val"]
    assert len(full_items) == len(cut_items) == 6
    pedestrians = 0
    for full_item, cut_item in zip(full_items, cut_items):
        full, _ = read_scenario(full_item, "val", config)
        cut, _ = read_scenario(cut_item, "val", config)
        assert (cut.num_native_steps, cut.current_step) == (10, full.current_step)
        np.testing.assert_array_equal(cut.origin, full.origin)
        observed = np.flatnonzero(full.valid[:, :10].any(axis=1))
        assert cut.track_id == [full.track_id[i] for i in observed]
        for name in HISTORY_ARRAYS:
            np.testing.assert_array_equal(getattr(cut, name)[:, :10], getattr(full, name)[observed, :10],
                                          err_msg=f"{cut.scenario_id}: {name}")
        for name in MAP_ARRAYS:
            np.testing.assert_array_equal(getattr(cut, name), getattr(full, name))
        pedestrians += sum(t.startswith("P") for t in cut.track_id)
    assert pedestrians > 0  # derived headings were compared
