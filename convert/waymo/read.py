"""Waymo Open Motion `Scenario` proto (one TFRecord record) -> schema v1 Scenario.

Parsing: `scenario_pb2.Scenario.FromString` (upb) parses the record and gives every scalar and list; fields the
public proto does not know are skipped by protobuf itself. The two hot loops, ~20k map points and ~7.5k object
states per scenario, are not read through the message objects (measured ~7x the parse itself) but decoded from
the record bytes with numpy: a short walk over the record's wire format finds where each track's states and each
map feature's points begin, and since protobuf writes a repeated message as consecutive, identically-shaped
records (a MapPoint is 29 bytes, an ObjectState with all ten fields 61), all of them are gathered and decoded at
once. Every such record's tag bytes are checked first; a track or feature whose records do not have that exact
shape (a missing or extra field, an unknown field, another field order) is read through the proto instead, so
the fast path never changes a value, only the time. Traffic-signal lane states (~1-3k per scenario) are decoded
the same way. What is still read through the proto (ids, types, lane links) is read in one pass into flat lists,
and links, gap splits and edges are built with numpy: per-link Python was most of the remaining time.

Tracks: every track, with `--tracks complete` only those valid on every native step plus the sdc and the tracks
to predict whatever their length (the schema validator exempts ego, focal and scored tracks). position = center
minus origin (origin = sdc center x, y, z at `current_time_index`), heading wrapped to [-pi, pi), velocity, size
(length, width, height) per valid step; all SOURCE. tracks_to_predict -> category SCORED and `difficulty` = the
proto's DifficultyLevel as given (0 NONE, 1 LEVEL_1, 2 LEVEL_2; also 0 for every track that is not to be
predicted, so `category` is what says "scored"); other tracks UNSCORED; objects_of_interest (track ids) ->
is_interest; sdc_track_index -> is_ego. WOMD has no focal track.

Map, in the order of `map_features` (a feature split at a gap gives consecutive polylines): lane -> LANE_CENTERLINE
(lane_type FREEWAY / SURFACE_STREET / BIKE, NONE for undefined; speed_limit_mph -> m/s, NaN where absent or 0;
`interpolating` is not kept), road_line -> ROAD_LINE + mark_type, road_edge -> ROAD_EDGE + road_edge_type,
crosswalk / speed_bump / driveway -> closed outlines (first point repeated unless already closed), stop_sign ->
one point. Edges ("dst is the <relation> of src"): entry_lanes PREDECESSOR, exit_lanes SUCCESSOR, left/right
neighbours LEFT/RIGHT_NEIGHBOR, left/right boundaries LEFT/RIGHT_BOUNDARY (lane -> the road line or road edge the
boundary segment names; each target once per lane), stop sign CONTROLS lane. Targets not in the map become
external edges by feature id. Dropped in v1: the index ranges of neighbour and boundary segments (which part of a
lane borders what), boundary_type of a segment (the road line carries its own type), `interpolating`.

Single-point polylines (WOMD has them: about 30% of scenarios) stay one point. Gaps: a lane, road line or road
edge whose consecutive points are more than `GAP_SPLIT_M` (5 m, ten times WOMD's ~0.5 m spacing) apart is split
there into separate polylines with the same source id, because resampling across the gap would invent a straight
road element that is not in the source (the real sample has road edges with 12-53 m jumps). Relations of a split
feature: SUCCESSOR leaves from its last piece and PREDECESSOR from its first, a link *to* a split lane arrives at
its first (SUCCESSOR) / last (PREDECESSOR) piece, every other relation connects every piece of the source to every
piece of the target, and the pieces are chained by SUCCESSOR / PREDECESSOR. Polygons are never split (their sides
can be long).

Dynamic map states: one signal per lane id that has a state at any step, in order of first appearance;
signal_lane = the lane's (first) polyline; signal_stop_point = the first stop point seen; signal_state[t, s] the
lane's state at step t, UNKNOWN where absent and on padded steps. A state for a lane not in the map is dropped and
counted in source_attributes["signals_without_lane"].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from google.protobuf.message import DecodeError
from waymo_open_dataset.protos import scenario_pb2

from ...schema import (
    SCHEMA_VERSION,
    AgentType,
    EdgeType,
    FieldSource,
    LaneType,
    MarkType,
    PolylineType,
    RoadEdgeType,
    Scenario,
    SignalState,
    TrackCategory,
)
from ..config import ConvertConfig
from ..errors import SkipScenario
from ..gc_pause import gc_paused
from ..map_builder import MapBuilder
from ..tracks import TrackStats, select_tracks
from .discover import parse_item
from .tfrecord import RecordError, looks_like_tf_example, read_record, read_varint

__all__ = ["GAP_SPLIT_M", "read_scenario", "scenario_from_proto"]

DATASET = "waymo"
SOURCE_VERSION = "womd-scenario"
NATIVE_DT_S = 0.1
DT_TOLERANCE_S = 5e-3  # real timestamps step by 0.09999..0.10002 s
GAP_SPLIT_M = 5.0
MPH_TO_MPS = 0.44704

_AGENT_TYPES = np.array([AgentType.UNKNOWN, AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST,
                         AgentType.OTHER], dtype=np.uint8)
_LANE_TYPES = np.array([LaneType.NONE, LaneType.FREEWAY, LaneType.SURFACE_STREET, LaneType.BIKE], dtype=np.uint8)
_MARK_TYPES = np.array([MarkType.UNKNOWN, MarkType.DASHED_WHITE, MarkType.SOLID_WHITE, MarkType.DOUBLE_SOLID_WHITE,
                        MarkType.DASHED_YELLOW, MarkType.DOUBLE_DASH_YELLOW, MarkType.SOLID_YELLOW,
                        MarkType.DOUBLE_SOLID_YELLOW, MarkType.PASSING_DOUBLE_YELLOW], dtype=np.uint8)
_MAX_SIGNAL = int(max(SignalState))
_SUCC, _PRED = int(EdgeType.SUCCESSOR), int(EdgeType.PREDECESSOR)
_PREDECESSOR = int(EdgeType.PREDECESSOR)
_SUCCESSOR = int(EdgeType.SUCCESSOR)
_LEFT_NEIGHBOR = int(EdgeType.LEFT_NEIGHBOR)
_RIGHT_NEIGHBOR = int(EdgeType.RIGHT_NEIGHBOR)
_LEFT_BOUNDARY = int(EdgeType.LEFT_BOUNDARY)
_RIGHT_BOUNDARY = int(EdgeType.RIGHT_BOUNDARY)
_CONTROLS = int(EdgeType.CONTROLS)
_ROAD_EDGE_TYPES = np.array([RoadEdgeType.UNKNOWN, RoadEdgeType.BOUNDARY, RoadEdgeType.MEDIAN], dtype=np.uint8)

# MapFeature oneof field number -> (name, our type, field number of its points, is a polygon)
_FEATURES = {
    3: ("lane", PolylineType.LANE_CENTERLINE, 8, False),
    4: ("road_line", PolylineType.ROAD_LINE, 2, False),
    5: ("road_edge", PolylineType.ROAD_EDGE, 2, False),
    7: ("stop_sign", PolylineType.STOP_SIGN, 2, False),
    8: ("crosswalk", PolylineType.CROSSWALK, 1, True),
    9: ("speed_bump", PolylineType.SPEED_BUMP, 1, True),
    10: ("driveway", PolylineType.DRIVEWAY, 1, True),
}
_FEATURE_NUMBER = {name: number for number, (name, *_rest) in _FEATURES.items()}
_POINTS_FIELD = {number: points for number, (_, _, points, _) in _FEATURES.items()}
_SPLITTABLE = {PolylineType.LANE_CENTERLINE, PolylineType.ROAD_LINE, PolylineType.ROAD_EDGE}

# Wire shapes of the fast path: MapPoint {1: x, 2: y, 3: z} doubles = 27 bytes behind a 2-byte key + length
# (x, y, z at bytes 3, 12, 21 of the record);
# ObjectState {2..4: doubles, 5..10: floats, 11: bool} = 59 bytes behind key 0x1a (Track field 3) + length.
_POINT_BYTES = 29
_RAW_POINT = np.dtype((np.void, _POINT_BYTES))
_STATE_BYTES = 61
_STATE_TAGS = ((0, 0x1A), (1, 59), (2, 0x11), (11, 0x19), (20, 0x21), (29, 0x2D), (34, 0x35), (39, 0x3D),
               (44, 0x45), (49, 0x4D), (54, 0x55), (59, 0x58))
_STATE_FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading", "velocity_x",
                 "velocity_y")
_STATE_DTYPE = np.dtype({"names": [*_STATE_FIELDS, "valid"],
                         "formats": ["<f8"] * 3 + ["<f4"] * 6 + ["u1"],
                         "offsets": [3, 12, 21, 30, 35, 40, 45, 50, 55, 60], "itemsize": _STATE_BYTES})
_STATE_TAG_COLUMNS = np.array([c for c, _ in _STATE_TAGS])
_STATE_TAG_VALUES = np.array([v for _, v in _STATE_TAGS], dtype=np.uint8)
_RAW_STATE = np.dtype((np.void, _STATE_BYTES))


def _records(buf_np: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """A zero-copy array whose element i is the `dtype.itemsize` bytes starting at byte i of the buffer.

    Indexing it with record start positions gathers whole records with one fancy index (a memcpy each), which is
    several times faster than gathering an [n, width] uint8 block.
    """
    return np.ndarray(shape=(len(buf_np) - 64,), dtype=dtype, buffer=buf_np, offset=0, strides=(1,))


# ------------------------------------------------------------------------------------------------------------
# Wire-format walking (positions only; values come from the proto or from the numpy decode)
# ------------------------------------------------------------------------------------------------------------


def _first(buf: bytes, start: int, end: int, number: int) -> int:
    """Key position of the first varint / length-delimited field `number` in buf[start:end], or -1.

    Stops there: the fields before a track's states or a feature's points are few and short.
    """
    pos = start
    while pos < end:
        key_pos = pos
        key = buf[pos]
        pos += 1
        if key >= 0x80:
            key, pos = read_varint(buf, key_pos, end)
        wire = key & 7
        if wire == 2:
            if key >> 3 == number:
                return key_pos
            size = buf[pos]
            pos += 1
            if size >= 0x80:
                size, pos = read_varint(buf, pos - 1, end)
            pos += size
        elif wire == 0:
            if key >> 3 == number:
                return key_pos
            while buf[pos] >= 0x80:
                pos += 1
            pos += 1
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        else:
            raise ValueError(f"wire type {wire}")
    return -1


def _locate(buf: bytes) -> tuple[list[int], list[int], list[int]]:
    """Flat position lists: (first state key, payload end) per track, (oneof number, first point key, payload end)
    per feature, and (payload start, end) per dynamic map state.

    -1 where not found; the lists follow the proto's order of tracks, map_features and dynamic_map_states. The
    walk over the record's fields and the one over each feature's fields are written out inline (no per-field
    tuples, no per-feature call), and so are the two-byte lengths (nearly every track, feature and state): on the
    real record this took the walk from ~0.5 to ~0.35 ms.
    """
    tracks: list[int] = []
    features: list[int] = []
    signals: list[int] = []
    points_field = _POINTS_FIELD
    end = len(buf)
    pos = 0
    while pos < end:
        key_pos = pos
        key = buf[pos]
        pos += 1
        if key >= 0x80:
            key, pos = read_varint(buf, key_pos, end)
        wire = key & 7
        if wire == 2:
            size = buf[pos]
            pos += 1
            if size >= 0x80:  # two bytes inline (tracks, features, states: 128 B..16 KiB), else the general reader
                if pos < end and buf[pos] < 0x80:
                    size = (size & 0x7F) | (buf[pos] << 7)
                    pos += 1
                else:
                    size, pos = read_varint(buf, pos - 1, end)
            start = pos
            pos += size
            number = key >> 3
            if number == 8:  # a MapFeature: find its (last) known oneof and that one's first point
                kind, first, kind_end = 0, -1, -1
                sub = start
                while sub < pos:
                    sub_key_pos = sub
                    sub_key = buf[sub]
                    sub += 1
                    if sub_key >= 0x80:
                        sub_key, sub = read_varint(buf, sub_key_pos, pos)
                    sub_wire = sub_key & 7
                    if sub_wire == 2:
                        sub_size = buf[sub]
                        sub += 1
                        if sub_size >= 0x80:
                            if sub < pos and buf[sub] < 0x80:
                                sub_size = (sub_size & 0x7F) | (buf[sub] << 7)
                                sub += 1
                            else:
                                sub_size, sub = read_varint(buf, sub - 1, pos)
                        sub_start = sub
                        sub += sub_size
                        field = points_field.get(sub_key >> 3)
                        if field is not None:
                            kind, first, kind_end = sub_key >> 3, _first(buf, sub_start, sub, field), sub
                    elif sub_wire == 0:
                        while buf[sub] >= 0x80:
                            sub += 1
                        sub += 1
                    elif sub_wire == 1:
                        sub += 8
                    elif sub_wire == 5:
                        sub += 4
                    else:
                        raise ValueError(f"wire type {sub_wire}")
                features += (kind, first, kind_end)
            elif number == 2:
                tracks += (_first(buf, start, pos, 3), pos)
            elif number == 7:
                signals += (start, pos)
        elif wire == 0:
            while buf[pos] >= 0x80:
                pos += 1
            pos += 1
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        else:
            raise ValueError(f"wire type {wire}")
    return tracks, features, signals


# ------------------------------------------------------------------------------------------------------------
# Tracks
# ------------------------------------------------------------------------------------------------------------


def _state_starts(buf_np: np.ndarray, track_pos: list[int], num_steps: int) -> np.ndarray:
    """Key position [A, N] of each state record, -1 for a track whose states are not one run of short records.

    States differ in size (an invalid state is often just center_z + valid, 13 bytes), so each position follows
    from the previous one's length byte: one numpy step per time step, over all tracks at once.
    """
    first, ends = np.array(track_pos, dtype=np.int64).reshape(-1, 2).T
    by_step = np.empty((num_steps, len(first)), dtype=np.int64)  # filled a step (a contiguous row) at a time
    ok = first >= 0
    pos = np.where(ok, first, 0)
    limit = len(buf_np) - 64
    length_byte = buf_np[1:]  # the byte after each position
    for t in range(num_steps):  # three numpy calls a step: this loop is most of the cost of the tracks
        by_step[t] = pos
        pos += np.take(length_byte, pos, mode="clip")  # past the data: padding zeros, as at `limit` itself
        pos += 2
    # A position past `limit` stands for `limit` (from there on every step adds 2 and reads a padding zero).
    np.minimum(by_step, limit, out=by_step)
    starts = np.ascontiguousarray(by_step.T)
    ok &= ((buf_np[starts] == 0x1A) & (buf_np[starts + 1] < 0x80)).all(axis=1) & (pos <= ends)
    starts[~ok] = -1
    return starts


def _track_arrays(proto: scenario_pb2.Scenario, buf_np: np.ndarray, track_pos: list[int],
                  num_steps: int, where: str) -> dict[str, np.ndarray]:
    """State fields as [A, N] arrays (float64 / float32 / bool), decoded in bulk where the wire shape allows.

    Fast shapes: the full 61-byte state, and the 13-byte invalid state (center_z, valid=false), whose values are
    not used. Any other state is read through the proto.
    """
    tracks = proto.tracks
    num_tracks = len(tracks)
    counts = np.array([len(t.states) for t in tracks], dtype=np.int64)
    if num_tracks and (counts != num_steps).any():
        bad = int(np.flatnonzero(counts != num_steps)[0])
        raise SkipScenario("track length mismatch", f"{where}: track {tracks[bad].id} has {counts[bad]} states, "
                           f"the scenario {num_steps} timestamps")
    out = {name: np.zeros((num_tracks, num_steps), dtype=np.float64 if i < 3 else np.float32)
           for i, name in enumerate(_STATE_FIELDS)}
    out["valid"] = np.zeros((num_tracks, num_steps), dtype=bool)
    if num_tracks == 0 or num_steps == 0:
        return out
    if len(track_pos) != 2 * num_tracks:
        track_pos = [-1, -1] * num_tracks
    starts = _state_starts(buf_np, track_pos, num_steps)
    flat = starts.ravel()
    raw = _records(buf_np, _RAW_STATE)[np.maximum(flat, 0)]
    rows = raw.view(np.uint8).reshape(len(flat), _STATE_BYTES)
    full = (rows[:, _STATE_TAG_COLUMNS] == _STATE_TAG_VALUES).all(axis=1) & (rows[:, 60] <= 1) & (flat >= 0)
    short_invalid = (flat >= 0) & (rows[:, 1] == 11) & (rows[:, 2] == 0x21) & (rows[:, 11] == 0x58) & \
        (rows[:, 12] == 0)
    decoded = raw.view(_STATE_DTYPE).reshape(num_tracks, num_steps)
    full_cells = full.reshape(num_tracks, num_steps)
    for name in (*_STATE_FIELDS, "valid"):  # a masked copy: several times faster than a 2-D fancy assignment
        np.copyto(out[name], decoded[name], where=full_cells, casting="unsafe")
    slow = ~(full | short_invalid)
    for cell in np.flatnonzero(slow).tolist():  # the general path: through the message objects
        a, t = divmod(cell, num_steps)
        state = tracks[a].states[t]
        for name in _STATE_FIELDS:
            out[name][a, t] = getattr(state, name)
        out["valid"][a, t] = state.valid
    return out


# ------------------------------------------------------------------------------------------------------------
# Map
# ------------------------------------------------------------------------------------------------------------


def _lookup(table: np.ndarray, values: np.ndarray, fallback: int) -> np.ndarray:
    """table[values] where a value indexes the table, `fallback` elsewhere (enum values newer than the table)."""
    inside = (values >= 0) & (values < len(table))
    return np.where(inside, table[np.where(inside, values, 0)], fallback).astype(np.uint8)


def _scan_features(features) -> dict[str, list]:  # noqa: ANN001 - a protobuf repeated container
    """Everything read per feature through the proto, in one pass into flat lists.

    Kind, point count, id, type, speed limit, stop-sign position, and every link target with 7 counts per linked
    feature (`linked`: lanes and stop signs; one count per EdgeType, in EdgeType order, which is also the order
    links are listed in): the map is then built with numpy. Building link tuples feature by feature was, measured,
    more than half of a real scenario's time. What is left is mostly upb making a Python object for every lane
    neighbour and boundary segment (~0.6 us each); an empty repeated field is not iterated.
    """
    kinds, counts, ids, sub_type, speed, targets, linked, link_counts, stops = [], [], [], [], [], [], [], [], []
    number = _FEATURE_NUMBER
    extend = targets.extend
    for i, f in enumerate(features):
        kind = number.get(f.WhichOneof("feature_data"), 0)
        kinds.append(kind)
        ids.append(f.id)
        if kind == 3:
            lane = f.lane
            counts.append(len(lane.polyline))
            sub_type.append(lane.type)
            speed.append(lane.speed_limit_mph)
            entry, exit_, left_n, right_n = lane.entry_lanes, lane.exit_lanes, lane.left_neighbors, lane.right_neighbors
            left_b, right_b = lane.left_boundaries, lane.right_boundaries
            extend(entry)
            extend(exit_)
            if left_n:
                extend([n.feature_id for n in left_n])
            if right_n:
                extend([n.feature_id for n in right_n])
            if left_b:
                extend([b.boundary_feature_id for b in left_b])
            if right_b:
                extend([b.boundary_feature_id for b in right_b])
            linked.append(i)
            link_counts.extend((len(entry), len(exit_), len(left_n), len(right_n), len(left_b), len(right_b), 0))
            continue
        speed.append(0.0)
        if kind == 4 or kind == 5:
            message = f.road_line if kind == 4 else f.road_edge
            counts.append(len(message.polyline))
            sub_type.append(message.type)
            continue
        sub_type.append(0)
        if kind == 7:
            stop = f.stop_sign
            has_position = stop.HasField("position")
            counts.append(1 if has_position else 0)
            if has_position:
                p = stop.position
                stops.append((i, p.x, p.y, p.z))
            lanes = stop.lane
            extend(lanes)
            linked.append(i)
            link_counts.extend((0, 0, 0, 0, 0, 0, len(lanes)))
        elif kind:
            counts.append(len(getattr(f, _FEATURES[kind][0]).polygon))
        else:
            counts.append(0)
    return {"kinds": kinds, "counts": counts, "ids": ids, "sub_type": sub_type, "speed": speed,
            "targets": targets, "linked": linked, "link_counts": link_counts, "stops": stops}


def _feature_points(features, buf_np: np.ndarray, feature_pos: list[int],  # noqa: ANN001
                    kinds: np.ndarray, counts: np.ndarray, stops: list[tuple[int, float, float, float]]
                    ) -> np.ndarray:
    """World points [P,3] of every feature in order (`counts` each), decoded in bulk where the wire shape allows.

    The decoded points and the few others (stop signs, features read through the proto) are stacked and put in
    feature order with one row gather: a 2-D fancy assignment of ~20k rows cost more than all the decoding.
    """
    n = len(kinds)
    if len(feature_pos) == 3 * n and n:
        pos = np.array(feature_pos, dtype=np.int64).reshape(n, 3)
        fast = (pos[:, 0] == kinds) & (pos[:, 1] >= 0) & (kinds != 7) & (counts > 0)
        first, ends = pos[:, 1], pos[:, 2]
        fast &= first + _POINT_BYTES * counts <= ends
    else:
        fast = np.zeros(n, dtype=bool)
        first = np.full(n, -1, dtype=np.int64)
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    total = int(offsets[-1])
    decoded = np.zeros((0, 3))
    if fast.any():
        fc = counts[fast]
        fast_start = np.cumsum(fc) - fc  # each fast feature's first row among the decoded points
        starts = np.repeat(first[fast] - _POINT_BYTES * fast_start, fc)
        starts += _POINT_BYTES * np.arange(len(starts))
        raw = _records(buf_np, _RAW_POINT)[starts]  # a void gather: ~8x faster than one of the structured dtype
        rows = raw.view(np.uint8).reshape(len(starts), _POINT_BYTES)
        ok = (rows[:, 1] == 27) & (rows[:, 2] == 0x09) & (rows[:, 11] == 0x11) & (rows[:, 20] == 0x19)
        ok &= rows[:, 0] == np.repeat(buf_np[first[fast]], fc)
        feature_ok = np.logical_and.reduceat(ok, fast_start)
        if not feature_ok.all():
            raw = raw[np.repeat(feature_ok, fc)]
            fast[np.flatnonzero(fast)[~feature_ok]] = False
        if len(raw):  # x, y, z of each (contiguous) record as one [n,3] strided view; the copy is aligned
            decoded = np.ndarray((len(raw), 3), dtype="<f8", buffer=raw, offset=3, strides=(_POINT_BYTES, 9)).copy()
    other = np.flatnonzero(~fast & (counts > 0))
    if not len(other):
        return decoded
    extra = [(x, y, z) for _, x, y, z in stops]
    for i in other[kinds[other] != 7].tolist():  # the general path: the proto objects
        name, _, _, polygon = _FEATURES[int(kinds[i])]
        message = getattr(features[i], name)
        extra.extend([(p.x, p.y, p.z) for p in (message.polygon if polygon else message.polyline)])
    # Row sources: decoded points in feature order, then stop signs (in order), then the proto-read features.
    other = np.concatenate([np.array([i for i, *_ in stops], dtype=np.int64), other[kinds[other] != 7]])
    source = np.zeros(n, dtype=np.int64)
    source[fast] = np.cumsum(counts[fast]) - counts[fast]
    source[other] = len(decoded) + np.cumsum(counts[other]) - counts[other]
    row = np.repeat(source - offsets[:-1], counts)
    row += np.arange(total)
    return np.take(np.concatenate([decoded, np.array(extra, dtype=np.float64).reshape(-1, 3)]), row, axis=0)


def _pieces(points: np.ndarray, counts: np.ndarray, kinds: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points [P',3] in polyline order (closed polygons repeat their first point), points per polyline, and the
    feature of each polyline (gap splits)."""
    polygon = (kinds >= 8) & (kinds <= 10)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    starts, lasts = offsets[:-1], offsets[1:] - 1
    close = polygon & (counts >= 2)
    if close.any():
        same = np.all(np.take(points, np.minimum(starts, len(points) - 1), axis=0)
                      == np.take(points, np.maximum(lasts, 0), axis=0), axis=1)
        close &= ~same
    out_counts = counts + close
    total = int(out_counts.sum())
    out_starts = np.cumsum(out_counts) - out_counts
    feature_of = np.repeat(np.arange(len(counts)), out_counts)
    index = np.repeat(starts - out_starts, out_counts)
    index += np.arange(total)
    index[out_starts[close] + counts[close]] = starts[close]  # the closing point repeats the first
    pts = np.take(points, index, axis=0)
    # Breaks: a new feature, or a gap inside a splittable feature, starts a polyline.
    breaks = np.zeros(total, dtype=bool)
    breaks[out_starts[out_counts > 0]] = True
    if total:
        dx = np.diff(pts[:, 0])
        dy = np.diff(pts[:, 1])
        dx *= dx
        dy *= dy
        dx += dy  # the squared planar step (the same sum as a row-wise dot product of two columns)
        gap = dx > GAP_SPLIT_M ** 2
        splittable = ((kinds >= 3) & (kinds <= 5))[feature_of]
        breaks[1:] |= gap & (feature_of[1:] == feature_of[:-1]) & splittable[1:]
    piece_start = np.flatnonzero(breaks)
    piece_counts = np.diff(np.append(piece_start, total))
    return pts, piece_counts, feature_of[piece_start]


def _expand(a0: np.ndarray, na: np.ndarray, b0: np.ndarray, nb: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair (a0 + p, b0 + q), p < na, q < nb, per row, a-major: sources, targets, and the row of each pair."""
    n = na * nb
    row = np.repeat(np.arange(len(n)), n)
    q = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    nb_row = nb[row]
    return a0[row] + q // nb_row, b0[row] + q % nb_row, row


def build_map(proto: scenario_pb2.Scenario, buf: bytes, buf_np: np.ndarray, feature_pos: list[int],
              origin: np.ndarray, config: ConvertConfig, where: str) -> dict[str, np.ndarray]:
    features = proto.map_features
    scan = _scan_features(features)
    kinds = np.array(scan["kinds"], dtype=np.int64)
    counts = np.array(scan["counts"], dtype=np.int64)
    points = _feature_points(features, buf_np, feature_pos, kinds, counts, scan["stops"])
    if not np.isfinite(points).all():
        raise SkipScenario("non-finite values", f"{where}: map points are not finite")
    keep = (kinds > 0) & (counts > 0)  # a feature with no points (or of a kind this proto does not name) is dropped
    kept = np.flatnonzero(keep)
    sub_type = np.array(scan["sub_type"], dtype=np.int64)[kept]
    speed_mph = np.array(scan["speed"], dtype=np.float64)[kept]
    ids = np.array(scan["ids"], dtype=np.int64)[kept]
    # A dropped feature has no points (counts 0), so the points need no selection.
    kinds, counts = kinds[kept], counts[kept]
    points, piece_counts, piece_feature = _pieces(points, counts, kinds)
    n_features = len(kept)
    ptype = np.zeros(n_features, dtype=np.uint8)
    for number, (_, polyline_type, _, _) in _FEATURES.items():
        ptype[kinds == number] = polyline_type
    lane_type = np.where(kinds == 3, _lookup(_LANE_TYPES, sub_type, LaneType.NONE), 0).astype(np.uint8)
    mark_type = np.where(kinds == 4, _lookup(_MARK_TYPES, sub_type, MarkType.UNKNOWN), 0).astype(np.uint8)
    edge_type = np.where(kinds == 5, _lookup(_ROAD_EDGE_TYPES, sub_type, RoadEdgeType.UNKNOWN), 0).astype(np.uint8)
    speed = np.where((kinds == 3) & (speed_mph > 0), speed_mph * MPH_TO_MPS, np.nan).astype(np.float32)

    builder = MapBuilder()
    builder.extend(points, piece_counts, ptype[piece_feature], ids[piece_feature],
                   lane_type=lane_type[piece_feature], mark_type=mark_type[piece_feature],
                   road_edge_type=edge_type[piece_feature], speed_limit_mps=speed[piece_feature])
    n_pieces = len(piece_feature)
    first_piece = np.full(n_features, -1, dtype=np.int64)
    last_piece = np.full(n_features, -1, dtype=np.int64)
    last_piece[piece_feature] = np.arange(n_pieces)  # the last write per feature wins: its last piece
    first_piece[piece_feature[::-1]] = np.arange(n_pieces)[::-1]
    # The pieces of a split feature follow each other: per feature, its SUCCESSOR chain, then its PREDECESSOR one.
    split = np.flatnonzero(last_piece > first_piece)
    if len(split):
        chain = last_piece[split] - first_piece[split]
        row = np.repeat(np.arange(len(split)), 2 * chain)
        q = np.arange(len(row)) - np.repeat(np.cumsum(2 * chain) - 2 * chain, 2 * chain)
        is_pred = q >= chain[row]
        piece = first_piece[split][row] + q % chain[row]
        builder.link_typed(piece + is_pred, np.where(is_pred, _PRED, _SUCC), piece + 1 - is_pred)
    # Each link target once per (feature, relation), in first-seen order.
    position = np.cumsum(keep) - 1  # source feature index -> kept position
    num_features = len(keep)
    link_counts = np.zeros((num_features, 7), dtype=np.int64)
    link_counts[scan["linked"]] = np.array(scan["link_counts"], dtype=np.int64).reshape(-1, 7)
    link_counts = link_counts.ravel()
    link_feature = np.repeat(np.repeat(np.arange(num_features), 7), link_counts)
    relation = np.repeat(np.tile(np.arange(7), num_features), link_counts)
    target = np.array(scan["targets"], dtype=np.int64)
    live = keep[link_feature]
    src_j, relation, target = position[link_feature[live]], relation[live], target[live]
    group = src_j * 7 + relation
    order = np.lexsort((np.arange(len(target)), target, group))
    new = np.ones(len(order), dtype=bool)
    new[1:] = (group[order[1:]] != group[order[:-1]]) | (target[order[1:]] != target[order[:-1]])
    first_seen = np.sort(order[new])
    src_j, relation, target = src_j[first_seen], relation[first_seen], target[first_seen]
    # A target id names the first kept feature with that id.
    unique_ids, first_position = np.unique(ids, return_index=True)
    at = np.minimum(np.searchsorted(unique_ids, target), max(len(unique_ids) - 1, 0))
    found = unique_ids[at] == target if len(unique_ids) else np.zeros(len(target), dtype=bool)
    dst_j = first_position[at] if len(unique_ids) else np.zeros(len(target), dtype=np.int64)
    succ, pred = relation == _SUCC, relation == _PRED
    external = ~found
    builder.link_external_many(np.where(succ, last_piece[src_j], first_piece[src_j])[external], relation[external],
                               target[external])
    src_j, dst_j, relation, succ, pred = src_j[found], dst_j[found], relation[found], succ[found], pred[found]
    # SUCCESSOR leaves the last piece for the target's first, PREDECESSOR the first for the last; every other
    # relation joins every piece of the source to every piece of the target.
    both = ~(succ | pred)
    a0 = np.where(succ, last_piece[src_j], first_piece[src_j])
    b0 = np.where(pred, last_piece[dst_j], first_piece[dst_j])
    na = np.where(both, last_piece[src_j] - first_piece[src_j] + 1, 1)
    nb = np.where(both, last_piece[dst_j] - first_piece[dst_j] + 1, 1)
    srcs, dsts, row = _expand(a0, na, b0, nb)
    rel = relation[row]
    for r in np.unique(rel).tolist():
        mask = rel == r
        builder.link(srcs[mask], EdgeType(r), dsts[mask])
    arrays = builder.build(origin, config.map_spacing_m, config.map_tolerance_m)
    lanes = first_position[kinds[first_position] == 3]
    arrays["_lane_piece"] = dict(zip(ids[lanes].tolist(), first_piece[lanes].tolist()))
    return arrays


# ------------------------------------------------------------------------------------------------------------
# Signals
# ------------------------------------------------------------------------------------------------------------


# TrafficSignalLaneState {1: lane (a non-negative varint, n = 1-9 bytes), 2: state (1 byte), 3: stop_point (a 27-byte
# MapPoint)} behind key 0x0a + a one-byte length: 34 + n bytes.
_STOP_DTYPE = np.dtype({"names": ["x", "y", "z"], "formats": ["<f8"] * 3, "offsets": [1, 10, 19], "itemsize": 27})
_RAW_STOP = np.dtype((np.void, 27))


def _repeated_layout(buf_np: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray | None:
    """Lane-state record positions [S, K] where every step's records have the byte layout of the first step's
    (the same lanes in the same order, so the same record lengths: usual, as signals change state, not number);
    else None.

    One short walk over the first step gives the layout; a record's position follows from its predecessor's
    position and length byte, so where every step has the first step's payload size and every record the first
    step's length byte, these are exactly the positions that the step-by-step walk would find.
    """
    limit = len(buf_np) - 64
    if not len(start) or end.max() > limit:
        return None
    width = end - start
    if width[0] <= 0 or (width != width[0]).any():
        return None
    layout = []
    pos, stop = int(start[0]), int(end[0])
    while pos < stop and len(layout) <= 4096:
        layout.append(pos)
        pos += 2 + int(buf_np[pos + 1])
    if pos != stop:
        return None
    table = np.add.outer(start, np.array(layout, dtype=np.int64) - start[0])
    if not (buf_np[table + 1] == buf_np[table[0] + 1]).all():
        return None
    return table


def _lane_states_fast(buf_np: np.ndarray, spans: list[int], num_steps: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """(lane, state, stop point [K,3]) of every lane state in step order and lane states per step, decoded from the
    record bytes (`spans`: payload start, end per step, flat); None unless every record has exactly the common
    shape (then the proto is read instead).

    Like the track states: one numpy step per lane-state index, over all time steps at once.
    """
    spans = np.array(spans[:2 * num_steps], dtype=np.int64).reshape(-1, 2)
    start, end = spans[:, 0], spans[:, 1]
    limit = len(buf_np) - 64
    table = _repeated_layout(buf_np, start, end)
    if table is None:
        pos = start.copy()
        rows = []
        active = pos < end
        while active.any():
            if len(rows) > 4096:
                return None
            at = np.minimum(pos, limit)
            rows.append(np.where(active, at, -1))
            pos = np.where(active, at + 2 + buf_np[at + 1], pos)
            active = pos < end
        if (pos != end).any():
            return None
        table = np.stack(rows, axis=1) if rows else np.zeros((len(spans), 0), dtype=np.int64)
    present = table >= 0
    p = table[present]  # record positions, step-major
    length = buf_np[p + 1].astype(np.int64)
    n = length - 32  # bytes of the lane id varint
    ok = (buf_np[p] == 0x0A) & (length < 0x80) & (buf_np[p + 2] == 0x08) & (n >= 1) & (n <= 9)
    lane = np.zeros(len(p), dtype=np.int64)
    # Byte j of every id at once, up to the longest id only: the bytes past an id's own change nothing.
    for j in range(int(np.clip(n.max(), 0, 9)) if len(n) else 0):
        byte = buf_np[p + 3 + j].astype(np.int64)
        inside = j < n
        ok &= ~inside | ((byte >= 0x80) == (j < n - 1))
        lane |= np.where(inside, (byte & 0x7F) << (7 * j), 0)
    q = p + 3 + np.clip(n, 0, 9)
    ok &= (buf_np[q] == 0x10) & (buf_np[q + 1] < 0x80) & (buf_np[q + 2] == 0x1A) & (buf_np[q + 3] == 27)
    ok &= (buf_np[q + 4] == 0x09) & (buf_np[q + 13] == 0x11) & (buf_np[q + 22] == 0x19)
    if not ok.all():
        return None
    stop = _records(buf_np, _RAW_STOP)[q + 4].view(_STOP_DTYPE)
    stops = np.stack([stop["x"], stop["y"], stop["z"]], axis=1)
    return lane, buf_np[q + 1].astype(np.int64), stops, present.sum(axis=1)


def _signals(proto: scenario_pb2.Scenario, buf_np: np.ndarray, signal_pos: list[int],
             lane_piece: dict[int, int], origin: np.ndarray, horizon: int, num_steps: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Signal columns in order of first appearance: lane states decoded in bulk where the wire shape allows,
    else read from the proto in one flat pass; the rest is numpy."""
    steps = proto.dynamic_map_states
    fast = _lane_states_fast(buf_np, signal_pos, num_steps) if len(signal_pos) == 2 * len(steps) else None
    if fast is not None:
        lane, states, all_stops, per_step = fast
        return _signal_arrays(lane, states, per_step, lambda i: tuple(all_stops[i].tolist()), lane_piece, origin,
                              horizon)
    lanes_flat: list[int] = []
    states_flat: list[int] = []
    per_step: list[int] = []
    for dms in steps[:num_steps] if len(steps) > num_steps else steps:
        lane_states = dms.lane_states
        per_step.append(len(lane_states))
        for ls in lane_states:
            lanes_flat.append(ls.lane)
            states_flat.append(ls.state)
    step_start = np.cumsum(per_step) - per_step

    def stop_point(i: int) -> tuple[float, float, float]:
        t = int(np.searchsorted(step_start, i, side="right")) - 1
        p = steps[t].lane_states[i - int(step_start[t])].stop_point
        return p.x, p.y, p.z

    return _signal_arrays(np.array(lanes_flat, dtype=np.int64), np.array(states_flat, dtype=np.int64),
                          np.array(per_step, dtype=np.int64), stop_point, lane_piece, origin, horizon)


def _signal_arrays(lane: np.ndarray, states: np.ndarray, per_step: np.ndarray, stop_point,  # noqa: ANN001
                   lane_piece: dict[int, int], origin: np.ndarray, horizon: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Columns, stop points (`stop_point(i)` of lane state i), states [horizon, S] and the dropped lane count."""
    known_ids = np.fromiter(lane_piece, dtype=np.int64, count=len(lane_piece))
    known = np.isin(lane, known_ids)
    dropped = len(np.unique(lane[~known]))
    flat = np.flatnonzero(known)
    ids, first, inverse = np.unique(lane[flat], return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # columns in order of first appearance
    column = np.empty(len(ids), dtype=np.int64)
    column[order] = np.arange(len(ids))
    state = np.zeros((horizon, len(ids)), dtype=np.uint8)
    if len(flat):
        value = states[flat]
        step_of = np.repeat(np.arange(len(per_step)), per_step)
        state[step_of[flat], column[inverse.ravel()]] = np.where((value >= 0) & (value <= _MAX_SIGNAL), value, 0)
    stop_points = [stop_point(i) for i in flat[first[order]].tolist()]  # where each signal's lane first appears
    lanes = np.array([lane_piece[lane_id] for lane_id in ids[order].tolist()], dtype=np.int32)
    stops = (np.array(stop_points, dtype=np.float64).reshape(-1, 3) - origin).astype(np.float32)
    if not np.isfinite(stops).all():
        raise SkipScenario("non-finite values", "traffic signal stop point is not finite")
    return lanes, stops, state, dropped


# ------------------------------------------------------------------------------------------------------------
# Entry points
# ------------------------------------------------------------------------------------------------------------


def _load(item: str) -> tuple[bytes, str]:
    try:
        path, index, offset, length, problem = parse_item(item)
    except ValueError as exc:
        raise SkipScenario("not a WOMD record item", str(exc)) from exc
    if problem is not None:
        kind, _, at = problem.partition("@")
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
        raise SkipScenario("longer than horizon", f"{where}: {num_steps} steps > --horizon {config.horizon}")
    if not proto.tracks:
        raise SkipScenario("empty scenario", f"{where}: scenario {sid} has no tracks")
    buf_np = np.concatenate([np.frombuffer(data, dtype=np.uint8), np.zeros(64, dtype=np.uint8)])  # gathers may overrun
    try:
        track_pos, feature_pos, signal_pos = _locate(data)
    except (ValueError, IndexError):  # protobuf accepted it, our walker did not: use the slow path throughout
        track_pos, feature_pos, signal_pos = [], [], []
    s = _track_arrays(proto, buf_np, track_pos, num_steps, where)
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

    track_ids = [t.id for t in proto.tracks]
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
    is_interest = np.array([t in interest_ids for t in track_ids], dtype=bool)
    types = np.array([t.object_type for t in proto.tracks], dtype=np.int64)
    agent_type = np.where((types >= 0) & (types < len(_AGENT_TYPES)), _AGENT_TYPES[np.clip(types, 0, 4)],
                          AgentType.UNKNOWN).astype(np.uint8)

    # The sdc and the tracks to predict stay whatever their length: they are what WOMD scores.
    keep, stats = select_tracks(valid, is_ego | (category == TrackCategory.SCORED), config.track_filter)
    horizon = config.horizon
    num_kept = int(keep.sum())
    v = valid[keep]
    mask3 = v[:, :, None]

    def pad(values: np.ndarray) -> np.ndarray:
        out = np.zeros((num_kept, horizon, *values.shape[2:]), dtype=np.float32)
        out[:, :num_steps] = values
        return out

    position = pad(np.where(mask3, np.stack([s["center_x"][keep] - origin[0], s["center_y"][keep] - origin[1],
                                             s["center_z"][keep] - origin[2]], axis=-1), 0.0))
    heading_raw = s["heading"][keep].astype(np.float64)
    heading = pad(np.where(v, np.mod(heading_raw + np.pi, 2 * np.pi) - np.pi, 0.0))
    velocity = pad(np.where(mask3, np.stack([s["velocity_x"][keep], s["velocity_y"][keep]], axis=-1), 0.0))
    size = pad(np.where(mask3, np.stack([s["length"][keep], s["width"][keep], s["height"][keep]], axis=-1), 0.0))
    valid_out = np.zeros((num_kept, horizon), dtype=bool)
    valid_out[:, :num_steps] = v

    map_arrays = build_map(proto, data, buf_np, feature_pos, origin, config, where)
    lane_piece = map_arrays.pop("_lane_piece")
    signal_lane, signal_stop, signal_state, dropped = _signals(proto, buf_np, signal_pos, lane_piece, origin, horizon,
                                                                     num_steps)
    attributes = {"sdc_track_index": str(sdc)}
    if dropped:
        attributes["signals_without_lane"] = str(dropped)

    scenario = Scenario(
        schema_version=SCHEMA_VERSION,
        dataset=DATASET,
        source_version=SOURCE_VERSION,
        split=split,
        scenario_id=str(sid),
        dt=NATIVE_DT_S,
        num_native_steps=num_steps,
        current_step=current,
        horizon=horizon,
        origin=origin,
        map_spacing_m=config.map_spacing_m,
        track_filter=config.track_filter,
        field_sources={"position_z": FieldSource.SOURCE, "heading": FieldSource.SOURCE,
                       "velocity": FieldSource.SOURCE, "size": FieldSource.SOURCE},
        converter=config.converter_meta(),
        source_attributes=attributes,
        track_id=[str(track_ids[i]) for i in np.flatnonzero(keep)],
        agent_type=agent_type[keep],
        category=category[keep],
        is_ego=is_ego[keep],
        is_focal=np.zeros(num_kept, dtype=bool),
        is_interest=is_interest[keep],
        difficulty=difficulty[keep],
        position=position,
        heading=heading,
        velocity=velocity,
        size=size,
        valid=valid_out,
        signal_lane=signal_lane,
        signal_stop_point=signal_stop,
        signal_state=signal_state,
        **map_arrays,
    )
    return scenario, stats
