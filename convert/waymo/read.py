"""Waymo Open Motion `Scenario` proto (one TFRecord record) -> schema v1 Scenario: framing, parsing, and assembling.

Parsing: `scenario_pb2.Scenario.FromString` (upb) parses the record and gives every scalar and list; fields the
public proto does not know are skipped by protobuf itself. The two hot loops, ~20k map points and ~7.5k object
states per scenario, are not read through the message objects (several times the parse itself) but decoded from
the record bytes with numpy: `wire.locate` finds where each track's states, each map feature's points and each
step's signal states begin, and `track_states`, `map_features` and `signals` decode them in bulk, each falling back
to the proto for what its byte layouts cannot read.

Tracks: every track, with `--tracks complete` only those valid on every native step plus the sdc and the tracks
to predict whatever their length (the schema validator exempts ego, focal and scored tracks). position = center
minus origin (origin = sdc center x, y, z at `current_time_index`), heading wrapped to [-pi, pi), velocity, size
(length, width, height) per valid step; all SOURCE. tracks_to_predict -> category SCORED and `difficulty` = the
proto's DifficultyLevel as given (0 NONE, 1 LEVEL_1, 2 LEVEL_2; also 0 for every track that is not to be
predicted, so `category` is what says "scored"); other tracks UNSCORED; objects_of_interest (track ids) ->
is_interest; sdc_track_index -> is_ego. WOMD has no focal track. Map: map_features.py; signals: signals.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from google.protobuf.message import DecodeError
from smartpretrain.convert.assemble import NativeTracks, assemble_scenario, wrap_angle
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario, longer_than_horizon
from smartpretrain.convert.gc_pause import gc_paused
from smartpretrain.convert.tracks import TrackStats, select_tracks
from smartpretrain.convert.waymo.discover import EMPTY_FILE, parse_item
from smartpretrain.convert.waymo.map_features import GAP_SPLIT_M, build_map
from smartpretrain.convert.waymo.signals import read_signals
from smartpretrain.convert.waymo.tfrecord import RecordError, looks_like_tf_example, read_record
from smartpretrain.convert.waymo.track_states import track_arrays
from smartpretrain.convert.waymo.wire import locate
from smartpretrain.schema import AgentType, FieldSource, Scenario, TrackCategory
from waymo_open_dataset.protos import scenario_pb2

__all__ = ["GAP_SPLIT_M", "read_scenario", "scenario_from_proto"]

DATASET = "waymo"
SOURCE_VERSION = "womd-scenario"
NATIVE_DT_S = 0.1
DT_TOLERANCE_S = 5e-3  # real timestamps step by 0.09999..0.10002 s
_AGENT_TYPES = np.array([AgentType.UNKNOWN, AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST,
                         AgentType.OTHER], dtype=np.uint8)


def _load(item: str) -> tuple[bytes, str]:
    try:
        path, index, offset, length, problem = parse_item(item)
    except ValueError as exc:
        raise SkipScenario("not a WOMD record item", str(exc)) from exc
    if problem is not None:
        kind, _, at = problem.partition("@")
        if kind == EMPTY_FILE.replace(" ", "-"):
            raise SkipScenario("empty file", f"{path}: 0 bytes, no records")
        reason = "truncated file" if kind == "truncated-file" else "corrupt record"
        raise SkipScenario(reason, f"{path} record {index} at byte {at}: "
                           + ("the file ends inside this record" if reason == "truncated file" else
                              "length CRC mismatch, the rest of the file cannot be framed"))
    where = f"{path} record {index}"
    try:
        return read_record(path, offset, length, index), where
    except RecordError as exc:
        raise SkipScenario(exc.kind, str(exc)) from exc
    except OSError as exc:
        raise SkipScenario("unreadable file", f"{where}: {exc}") from exc


def read_scenario(item: str | Path, split: str, config: ConvertConfig) -> tuple[Scenario, TrackStats]:
    """Convert the record named by `item` (`<path>#<index>@<offset>+<length>`, see discover.py)."""
    with gc_paused():
        data, where = _load(str(item))
        return scenario_from_proto(data, split, config, where)


def _parse(data: bytes, where: str) -> scenario_pb2.Scenario:
    try:
        proto = scenario_pb2.Scenario.FromString(data)
    except DecodeError as exc:
        if looks_like_tf_example(data):
            raise SkipScenario("tf.Example records", f"{where} is a tf.train.Example (WOMD's tf_example format); "
                               f"convert the scenario TFRecords instead") from exc
        raise SkipScenario("not a Scenario proto", f"{where}: {exc}") from exc
    if not proto.tracks and not proto.map_features:
        if looks_like_tf_example(data):
            raise SkipScenario("tf.Example records", f"{where} is a tf.train.Example (WOMD's tf_example format); "
                               f"convert the scenario TFRecords instead")
        raise SkipScenario("empty scenario", f"{where}: no tracks and no map features")
    return proto


def scenario_from_proto(data: bytes, split: str, config: ConvertConfig, where: str = "record"
                        ) -> tuple[Scenario, TrackStats]:
    """The conversion proper, from a record's bytes (the reader above adds the framing)."""
    proto = _parse(data, where)
    sid = proto.scenario_id or where
    num_steps, current = _checked_steps(proto, sid, where, config)
    buf_np = np.concatenate([np.frombuffer(data, dtype=np.uint8), np.zeros(64, dtype=np.uint8)])  # gathers may overrun
    try:
        track_pos, feature_pos, signal_pos = locate(data)
    except (ValueError, IndexError):  # protobuf accepted it, our walker did not: use the slow path throughout
        track_pos, feature_pos, signal_pos = [], [], []
    s = track_arrays(proto, buf_np, track_pos, num_steps, where)
    valid = s["valid"]
    num_tracks = len(proto.tracks)
    sdc = int(proto.sdc_track_index)
    if not 0 <= sdc < num_tracks:
        raise SkipScenario("sdc_track_index out of range", f"{where}: {sdc} with {num_tracks} tracks")
    if not valid[sdc, current]:
        raise SkipScenario("sdc not valid at the current step", f"{where}: scenario {sid}")
    fields = ("center_x", "center_y", "center_z", "heading", "velocity_x", "velocity_y", "length", "width", "height")
    for name in fields:  # all values first (cheap); the valid ones only where some value is not finite
        if not np.isfinite(s[name]).all() and not np.isfinite(s[name][valid]).all():
            a, t = np.argwhere(valid & ~np.isfinite(s[name]))[0].tolist()
            raise SkipScenario("non-finite values", f"{where}: track {proto.tracks[a].id} step {t} {name}")
    origin = np.array([s["center_x"][sdc, current], s["center_y"][sdc, current], s["center_z"][sdc, current]])

    roles = _roles(proto, where, sdc)
    # The sdc and the tracks to predict stay whatever their length: they are what WOMD scores.
    keep, stats = select_tracks(valid, roles["is_ego"] | (roles["category"] == TrackCategory.SCORED),
                                config.track_filter)
    tracks = NativeTracks(
        track_id=[str(proto.tracks[i].id) for i in np.flatnonzero(keep)],
        **{name: values[keep] for name, values in roles.items()},
        valid=valid[keep], heading=wrap_angle(s["heading"][keep]),
        position=np.stack([s["center_x"][keep] - origin[0], s["center_y"][keep] - origin[1],
                           s["center_z"][keep] - origin[2]], axis=-1),
        velocity=np.stack([s["velocity_x"][keep], s["velocity_y"][keep]], axis=-1),
        size=np.stack([s["length"][keep], s["width"][keep], s["height"][keep]], axis=-1))

    map_arrays = build_map(proto, data, buf_np, feature_pos, origin, config, where)
    lane_piece = map_arrays.pop("_lane_piece")
    signal_lane, signal_stop, signal_state, dropped = read_signals(proto, buf_np, signal_pos, lane_piece, origin,
                                                                   config.horizon, num_steps)
    attributes = {"sdc_track_index": str(sdc)}
    if dropped:
        attributes["signals_without_lane"] = str(dropped)

    scenario = assemble_scenario(
        config, tracks, map_arrays, dataset=DATASET, source_version=SOURCE_VERSION, split=split,
        scenario_id=str(sid), dt=NATIVE_DT_S, current_step=current, origin=origin,
        field_sources={"position_z": FieldSource.SOURCE, "heading": FieldSource.SOURCE,
                       "velocity": FieldSource.SOURCE, "size": FieldSource.SOURCE},
        source_attributes=attributes, signal_lane=signal_lane, signal_stop_point=signal_stop,
        signal_state=signal_state,
    )
    return scenario, stats


def _checked_steps(proto: scenario_pb2.Scenario, sid: str, where: str, config: ConvertConfig) -> tuple[int, int]:
    """(native steps, current step), once the timestamps say 10 Hz and the scenario fits the horizon."""
    timestamps = np.array(proto.timestamps_seconds, dtype=np.float64)
    num_steps = len(timestamps)
    if num_steps < 2:
        raise SkipScenario("too few timestamps", f"{where}: scenario {sid} has {num_steps}")
    if not np.isfinite(timestamps).all() or np.abs(np.diff(timestamps) - NATIVE_DT_S).max() > DT_TOLERANCE_S:
        raise SkipScenario("timestamps not 10 Hz", f"{where}: scenario {sid} steps "
                           f"{np.diff(timestamps).min():.5f}..{np.diff(timestamps).max():.5f} s")
    current = int(proto.current_time_index)
    if not 0 <= current < num_steps:
        raise SkipScenario("current step out of range", f"{where}: current_time_index {current}, {num_steps} steps")
    if num_steps > config.horizon:
        raise longer_than_horizon(where, num_steps, config.horizon)
    if not proto.tracks:
        raise SkipScenario("empty scenario", f"{where}: scenario {sid} has no tracks")
    return num_steps, current


def _roles(proto: scenario_pb2.Scenario, where: str, sdc: int) -> dict[str, np.ndarray]:
    """Per track (module doc): is_ego, category (SCORED for tracks_to_predict), difficulty, is_interest, type."""
    num_tracks = len(proto.tracks)
    is_ego = np.zeros(num_tracks, dtype=bool)
    is_ego[sdc] = True
    category = np.full(num_tracks, TrackCategory.UNSCORED, dtype=np.uint8)
    difficulty = np.zeros(num_tracks, dtype=np.uint8)
    for required in proto.tracks_to_predict:
        if not 0 <= required.track_index < num_tracks:
            raise SkipScenario("tracks_to_predict out of range", f"{where}: index {required.track_index}")
        category[required.track_index] = TrackCategory.SCORED
        difficulty[required.track_index] = required.difficulty
    interest_ids = set(proto.objects_of_interest)
    is_interest = np.array([t.id in interest_ids for t in proto.tracks], dtype=bool)
    types = np.array([t.object_type for t in proto.tracks], dtype=np.int64)
    agent_type = np.where((types >= 0) & (types < len(_AGENT_TYPES)), _AGENT_TYPES[np.clip(types, 0, 4)],
                          AgentType.UNKNOWN).astype(np.uint8)
    return {"agent_type": agent_type, "category": category, "is_ego": is_ego, "is_interest": is_interest,
            "difficulty": difficulty}
