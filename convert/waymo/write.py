"""Write simulated scenes as WOMD TFRecords of `Scenario` protos (the release's `scenario/` format).

Why: the WOMD reader and the pipeline must run on many scenarios in the real byte layout; the real sample is one
record that may not be redistributed. The protos are built with the official `scenario_pb2` and framed by our
`tfrecord.write_records`, so the reader sees what a WOMD file holds:

- 91 steps at 10 Hz, current_time_index 10 (`testing`: the 11 history steps only), timestamps from 0 s;
- world coordinates (the scene's origin added), sizes per state, invalid states written as WOMD does (only
  center_z and valid=false: the 13-byte records of the real files);
- tracks: ids are ints, the AV is the sdc; tracks_to_predict = the focal agent and up to three more complete
  vehicles, each with a difficulty level; objects_of_interest = up to two complete tracks (by id);
- map: lanes (SURFACE_STREET or BIKE_LANE, 25 mph on street lanes) with entry/exit lanes, neighbours and left/
  right boundaries that reference road-line features: each painted line drawn once along the whole road, shared by
  the lanes beside it and continued across their segments' joints (sample/painted_lines.py; AV2 mark types mapped
  to WOMD road-line types; boundaries without paint get none), road edges along the kerbs (the drivable-area
  outlines, cut where they cross the road at the map's ends), both at WOMD's ~0.5 m point spacing, crosswalk
  polygons from the crossing edges, one or two stop signs at lane ends, a speed bump and a driveway;
- dynamic_map_states: a two-phase light cycle (GO, CAUTION, STOP) on the traffic-controlled lanes, phase by lane
  direction, stop point at the lane's start. The simulator does not expose its own light states, so this cycle is
  independent of the agents' motion.

The same seed always gives the same bytes.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from smartpretrain.convert.sample import Scene, SceneLane, scenario_seed, simulate_scene
from smartpretrain.convert.sample.curves import densify
from smartpretrain.convert.sample.painted_lines import kerb_pieces, painted_lines
from smartpretrain.convert.waymo.tfrecord import read_varint, write_records
from smartpretrain.schema.progress import progress_bar
from waymo_open_dataset.protos import map_pb2, scenario_pb2

__all__ = ["NUM_STEPS", "CURRENT_STEP", "reverse_field_order", "scene_to_proto", "write_sample", "write_sample_set"]

NUM_STEPS = 91
CURRENT_STEP = 10
LINE_SPACING_M = 0.5  # WOMD's point spacing (the real record's road lines and edges: a median of 0.49 m)
TEST_SPLITS = ("testing", "test")

_OBJECT_TYPES = {
    "vehicle": 1, "bus": 1, "pedestrian": 2, "cyclist": 3, "motorcyclist": 3, "riderless_bicycle": 3,
    "static": 4, "background": 4, "construction": 4, "unknown": 0,
}
_ROAD_LINE_TYPES = {  # AV2 LaneMarkType -> WOMD RoadLine.RoadLineType; NONE -> no road line at all
    "DASHED_WHITE": 1, "SOLID_WHITE": 2, "DOUBLE_SOLID_WHITE": 3, "DASHED_YELLOW": 4, "DOUBLE_DASH_YELLOW": 5,
    "SOLID_YELLOW": 6, "DOUBLE_SOLID_YELLOW": 7, "DASH_SOLID_YELLOW": 8, "SOLID_DASH_YELLOW": 8,
    "DASH_SOLID_WHITE": 1, "SOLID_DASH_WHITE": 2, "DOUBLE_DASH_WHITE": 1, "SOLID_BLUE": 2, "UNKNOWN": 0,
}
_GO, _CAUTION, _STOP = 6, 5, 4
_CYCLE_STEPS, _GO_STEPS, _CAUTION_STEPS = 200, 70, 30


def _set_points(repeated, xyz: np.ndarray) -> None:
    for x, y, z in xyz.tolist():
        point = repeated.add()
        point.x, point.y, point.z = x, y, z


def _light_state(step: int, phase: int, offset: int) -> int:
    u = (step + offset + phase * _CYCLE_STEPS // 2) % _CYCLE_STEPS
    return _GO if u < _GO_STEPS else _CAUTION if u < _GO_STEPS + _CAUTION_STEPS else _STOP


def _direction_phase(lane: SceneLane) -> int:
    d = lane.centerline[-1, :2] - lane.centerline[0, :2]
    angle = math.atan2(d[1], d[0]) % math.pi
    return int(math.pi / 4 <= angle < 3 * math.pi / 4)


def _add_map(proto: scenario_pb2.Scenario, scene: Scene, rng: np.random.Generator, num_steps: int) -> None:
    o = np.asarray(scene.origin, dtype=np.float64)
    next_id = _add_lanes(proto, scene, o, max([lane.lane_id for lane in scene.lanes] + [0]) + 1)
    for area in scene.areas:
        for kerb in kerb_pieces(area.outline, scene.lanes):
            feature = proto.map_features.add()
            feature.id = next_id
            next_id += 1
            feature.road_edge.type = map_pb2.RoadEdge.TYPE_ROAD_EDGE_BOUNDARY
            _set_points(feature.road_edge.polyline, densify(kerb, LINE_SPACING_M) + o)
    for crossing in scene.crosswalks:
        feature = proto.map_features.add()
        feature.id = next_id
        next_id += 1
        _set_points(feature.crosswalk.polygon, np.concatenate([crossing.edge1, crossing.edge2[::-1]]) + o)

    street = [lane for lane in scene.lanes if lane.lane_type != "BIKE" and not lane.is_intersection]
    controlled = [lane for lane in scene.lanes if lane.has_traffic_control] or \
        [lane for lane in scene.lanes if lane.is_intersection]
    uncontrolled = [lane for lane in street if not lane.has_traffic_control] or street
    for k in rng.choice(len(uncontrolled), size=min(len(uncontrolled), int(rng.integers(1, 3))), replace=False):
        lane = uncontrolled[int(k)]
        feature = proto.map_features.add()
        feature.id = next_id
        next_id += 1
        feature.stop_sign.lane.append(int(lane.lane_id))
        end = lane.centerline[-1] + o
        feature.stop_sign.position.x, feature.stop_sign.position.y, feature.stop_sign.position.z = end.tolist()
    for kind in ("speed_bump", "driveway"):
        if not street:
            break
        feature = proto.map_features.add()
        feature.id = next_id
        next_id += 1
        _set_points(getattr(feature, kind).polygon, _patch(kind, street[int(rng.integers(len(street)))]) + o)
    _add_signals(proto, controlled, int(rng.integers(_CYCLE_STEPS)), o, num_steps)


def _add_lanes(proto: scenario_pb2.Scenario, scene: Scene, o: np.ndarray, next_id: int) -> int:
    """Every lane as a LaneCenter, then the painted lines as road lines (ids from `next_id`); the next id."""
    lines, line_of = painted_lines(scene.lanes)
    line_ids = [next_id + k for k in range(len(lines))]
    for lane in scene.lanes:
        feature = proto.map_features.add()
        feature.id = int(lane.lane_id)
        womd = feature.lane
        womd.type = map_pb2.LaneCenter.TYPE_BIKE_LANE if lane.lane_type == "BIKE" else \
            map_pb2.LaneCenter.TYPE_SURFACE_STREET
        if lane.lane_type != "BIKE":
            womd.speed_limit_mph = 25.0
        womd.interpolating = bool(lane.is_intersection)
        _set_points(womd.polyline, lane.centerline + o)
        womd.entry_lanes.extend(int(x) for x in lane.predecessors)
        womd.exit_lanes.extend(int(x) for x in lane.successors)
        n = len(lane.centerline)
        for neighbor, repeated in ((lane.left_neighbor, womd.left_neighbors),
                                   (lane.right_neighbor, womd.right_neighbors)):
            if neighbor is not None:
                entry = repeated.add()
                entry.feature_id = int(neighbor)
                entry.self_start_index, entry.self_end_index = 0, n - 1
                entry.neighbor_start_index, entry.neighbor_end_index = 0, n - 1
        for side, mark, repeated in (("left", lane.left_mark, womd.left_boundaries),
                                     ("right", lane.right_mark, womd.right_boundaries)):
            if mark == "NONE":
                continue
            segment = repeated.add()
            segment.lane_start_index, segment.lane_end_index = 0, n - 1
            segment.boundary_feature_id = line_ids[line_of[(lane.lane_id, side)]]
            segment.boundary_type = _ROAD_LINE_TYPES.get(mark, 0)
    for feature_id, (points, mark) in zip(line_ids, lines):
        feature = proto.map_features.add()
        feature.id = feature_id
        feature.road_line.type = _ROAD_LINE_TYPES.get(mark, 0)
        _set_points(feature.road_line.polyline, densify(points, LINE_SPACING_M) + o)
    return next_id + len(lines)


def _patch(kind: str, lane: SceneLane) -> np.ndarray:
    """The corners (local frame) of a speed bump across `lane` at its middle (0.6 m deep), or of a 6 m x 6 m
    driveway entrance beside the road on its right."""
    mid = len(lane.centerline) // 2
    c = lane.centerline[mid]
    d = lane.centerline[min(mid + 1, len(lane.centerline) - 1)] - lane.centerline[max(mid - 1, 0)]
    u = d / max(float(np.hypot(d[0], d[1])), 1e-9)
    u[2] = 0.0
    nrm = np.array([-u[1], u[0], 0.0])
    if kind == "speed_bump":
        corners = [c - 0.3 * u - 1.75 * nrm, c + 0.3 * u - 1.75 * nrm, c + 0.3 * u + 1.75 * nrm,
                   c - 0.3 * u + 1.75 * nrm]
    else:
        base = c - 6.0 * nrm
        corners = [base - 3 * u, base + 3 * u, base + 3 * u - 6 * nrm, base - 3 * u - 6 * nrm]
    return np.stack(corners)


def _add_signals(proto: scenario_pb2.Scenario, controlled: list[SceneLane], offset: int, o: np.ndarray,
                 num_steps: int) -> None:
    """One dynamic map state per step: each controlled lane's light (cycling by its direction) and stop point."""
    phases = [(_direction_phase(lane), lane) for lane in controlled]
    for t in range(num_steps):
        dms = proto.dynamic_map_states.add()
        for phase, lane in phases:
            state = dms.lane_states.add()
            state.lane = int(lane.lane_id)
            state.state = _light_state(t, phase, offset)
            start = lane.centerline[0] + o
            state.stop_point.x, state.stop_point.y, state.stop_point.z = start.tolist()


def scene_to_proto(scene: Scene, *, split: str = "training") -> scenario_pb2.Scenario:
    """The scene as a WOMD `Scenario` (world coordinates; history only for the testing split)."""
    rng = np.random.default_rng(int(scene.scene_id.replace("-", "")[:15], 16))
    num_steps = CURRENT_STEP + 1 if split in TEST_SPLITS else scene.num_steps
    proto = scenario_pb2.Scenario()
    proto.scenario_id = scene.scene_id.replace("-", "")[:16]
    proto.timestamps_seconds.extend([round(0.1 * t, 6) for t in range(num_steps)])
    proto.current_time_index = scene.current_step
    o = np.asarray(scene.origin, dtype=np.float64)
    agents = [a for a in scene.agents if a.valid[:num_steps].any()]
    used = {int(a.track_id) for a in agents if a.track_id.isdigit()}
    spare = iter(i for i in range(1, 10**6) if i not in used)
    complete_vehicles: list[int] = []
    complete: list[int] = []
    focal = None
    for index, agent in enumerate(agents):
        track = proto.tracks.add()
        track.id = int(agent.track_id) if agent.track_id.isdigit() else next(spare)
        track.object_type = _OBJECT_TYPES.get(agent.object_type, 0)
        world = agent.position[:num_steps] + o
        length, width, height = (float(v) for v in agent.size)
        for t in range(num_steps):
            state = track.states.add()
            if not agent.valid[t]:
                state.center_z = 0.0
                state.valid = False
                continue
            state.center_x, state.center_y, state.center_z = world[t].tolist()
            state.length, state.width, state.height = length, width, height
            state.heading = float(agent.heading[t])
            state.velocity_x, state.velocity_y = (float(v) for v in agent.velocity[t])
            state.valid = True
        if agent.is_ego:
            proto.sdc_track_index = index
        elif agent.is_focal:
            focal = index
        elif agent.valid[:num_steps].all():
            complete.append(index)
            if track.object_type == 1:
                complete_vehicles.append(index)
    chosen = ([focal] if focal is not None else []) + [complete_vehicles[int(k)] for k in rng.choice(
        len(complete_vehicles), size=min(3, len(complete_vehicles)), replace=False)]
    for index in chosen:
        required = proto.tracks_to_predict.add()
        required.track_index = int(index)
        required.difficulty = int(rng.integers(1, 3))
    if complete:
        picks = rng.choice(len(complete), size=min(2, len(complete)), replace=False)
        proto.objects_of_interest.extend(proto.tracks[complete[int(k)]].id for k in sorted(picks))
    _add_map(proto, scene, rng, num_steps)
    return proto


def write_sample(out_dir: Path, num_scenarios: int, seed: int, *, split: str = "training", progress: bool = True,
                 per_file: int = 8) -> list[Path]:
    """Simulate `num_scenarios` scenes and write them, `per_file` to a TFRecord, under `out_dir` (a split folder).

    Files are named like the release: `<split>.tfrecord-00000-of-00003`. Returns the files in order.
    """
    out_dir = Path(out_dir)
    num_files = max(1, math.ceil(num_scenarios / per_file))
    bar = progress_bar(total=num_scenarios, desc=f"waymo {split}", unit="scenario", disable=not progress)
    paths = []
    with bar:
        for f in range(num_files):
            records = []
            for i in range(f * per_file, min(num_scenarios, (f + 1) * per_file)):
                scene = simulate_scene(scenario_seed(seed, i), num_steps=NUM_STEPS, current_step=CURRENT_STEP,
                                       dt=0.1)
                records.append(scene_to_proto(scene, split=split).SerializeToString())
                bar.update(1)
            paths.append(write_records(out_dir / f"{split}.tfrecord-{f:05d}-of-{num_files:05d}", records))
    return paths


def write_sample_set(out: Path, num_scenarios: int, seed: int, split: str, progress: bool) -> str:
    """`sp-convert sample waymo`: TFRecords in `out/<split>/`; returns what was written."""
    paths = write_sample(out / split, num_scenarios, seed, split=split, progress=progress)
    return f"wrote {num_scenarios} Waymo scenarios in {len(paths)} TFRecord file(s) to {out / split}"


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def reverse_field_order(data: bytes, descriptor=None) -> bytes:
    """The same message serialised with the fields of it and of every sub-message in descending field-number order.

    Protobuf lets a writer put fields in any order (only the elements of one repeated field keep theirs), and
    another writer than protobuf's own may; the reader must give the same result for such a record, and quickly
    (issue 13). Known sub-messages (by the descriptor, default `Scenario`) are rewritten recursively, unknown
    fields are moved as they are.
    """
    descriptor = descriptor or scenario_pb2.Scenario.DESCRIPTOR
    fields: list[tuple[int, bytes]] = []
    pos, end = 0, len(data)
    while pos < end:
        start = pos
        key, pos = read_varint(data, pos, end)
        number, wire = key >> 3, key & 7
        if wire == 0:
            _, pos = read_varint(data, pos, end)
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        elif wire == 2:
            size, body = read_varint(data, pos, end)
            pos = body + size
            field = descriptor.fields_by_number.get(number)
            if field is not None and field.type == field.TYPE_MESSAGE:
                payload = reverse_field_order(data[body:pos], field.message_type)
                fields.append((number, _varint(key) + _varint(len(payload)) + payload))
                continue
        else:
            raise ValueError(f"wire type {wire} at byte {start}")
        fields.append((number, data[start:pos]))
    fields.sort(key=lambda f: -f[0])  # stable: the elements of a repeated field keep their order
    return b"".join(raw for _, raw in fields)
