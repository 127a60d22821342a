"""Dynamic map states: traffic-signal lane states -> one signal column per controlled lane.

One signal per lane id that has a state at any step, in order of first appearance; signal_lane = the lane's (first)
polyline; signal_stop_point = the first stop point seen; signal_state[t, s] the lane's state at step t, UNKNOWN
where absent and on padded steps. A state for a lane not in the map is dropped and counted (the caller puts the
count in source_attributes["signals_without_lane"]). Lane states are decoded in bulk from the record bytes where
every one has the common shape (its three fields in any order), else read through the proto.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.convert.waymo.records import byte_records, put_in_xyz_order, xyz_order
from smartpretrain.schema import SignalState
from waymo_open_dataset.protos import scenario_pb2

_MAX_SIGNAL = int(max(SignalState))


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
    n = length - 32  # bytes of the lane id varint (the other two fields take 2 + 29), whatever the field order
    ok = (buf_np[p] == 0x0A) & (length < 0x80) & (n >= 1) & (n <= 9)
    n = np.clip(n, 1, 9)
    lane_at, state_at, stop_at = _lane_state_fields(buf_np, p, n, limit)
    ok &= lane_at >= 0
    lane_at, state_at, stop_at = np.maximum(lane_at, 0), np.maximum(state_at, 0), np.maximum(stop_at, 0)
    lane = np.zeros(len(p), dtype=np.int64)
    # Byte j of every id at once, up to the longest id only: the bytes past an id's own change nothing.
    for j in range(int(n.max()) if len(n) else 0):
        byte = buf_np[lane_at + j].astype(np.int64)
        inside = j < n
        ok &= ~inside | ((byte >= 0x80) == (j < n - 1))
        lane |= np.where(inside, (byte & 0x7F) << (7 * j), 0)
    ok &= (buf_np[state_at] < 0x80) & (buf_np[stop_at - 1] == 27)
    raw_stops = byte_records(buf_np, _RAW_STOP)[stop_at]
    field, order_ok = xyz_order(raw_stops.view(np.uint8).reshape(len(p), 27))
    ok &= order_ok
    if not ok.all():
        return None
    stop = raw_stops.view(_STOP_DTYPE)
    stops = np.stack([stop["x"], stop["y"], stop["z"]], axis=1)
    if field is not None:
        stops = put_in_xyz_order(stops, field)
    return lane, buf_np[state_at].astype(np.int64), stops, present.sum(axis=1)


_LANE_STATE_BIT = np.full(256, 8, dtype=np.uint8)  # key byte -> which of lane (1), state (2), stop_point (4)
_LANE_STATE_BIT[[0x08, 0x10, 0x1A]] = (1, 2, 4)
_LANE_STATE_SIZE = np.zeros(256, dtype=np.int64)  # key byte -> field bytes after the key (the lane's: 1 + n)
_LANE_STATE_SIZE[[0x10, 0x1A]] = (1, 28)


def _lane_state_fields(buf_np: np.ndarray, p: np.ndarray, n: np.ndarray, limit: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the lane id, the state and the stop point's payload begin in each TrafficSignalLaneState record at `p`
    (`n`: the lane varint's length), its three fields in any order; -1 for all three where a record does not hold
    exactly those three fields."""
    lane_at, state_at, stop_at = p + 3, p + 4 + n, p + 7 + n  # protobuf's order: lane, state, stop_point
    if ((buf_np[p + 2] == 0x08) & (buf_np[state_at - 1] == 0x10) & (buf_np[stop_at - 2] == 0x1A)).all():
        return lane_at, state_at, stop_at
    seen = np.zeros(len(p), dtype=np.uint8)
    lane_at, state_at, stop_at = (np.zeros(len(p), dtype=np.int64) for _ in range(3))
    pos = p + 2
    for _ in range(3):  # one field a round, over all records at once (lookup tables: few numpy calls)
        tag = buf_np[pos]
        seen |= _LANE_STATE_BIT[tag]
        is_lane, is_state, is_stop = tag == 0x08, tag == 0x10, tag == 0x1A
        lane_at += is_lane * pos  # each field is seen once in a record that passes, so the sums are its position
        state_at += is_state * pos
        stop_at += is_stop * pos
        pos = np.minimum(pos + 1 + _LANE_STATE_SIZE[tag] + is_lane * n, limit)
    bad = seen != 7
    lane_at += 1
    state_at += 1
    stop_at += 2
    for at in (lane_at, state_at, stop_at):
        at[bad] = -1
    return lane_at, state_at, stop_at


def read_signals(proto: scenario_pb2.Scenario, buf_np: np.ndarray, signal_pos: list[int],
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
    lanes_flat, states_flat, per_step = _lane_states_from_proto(steps, num_steps)
    step_start = np.cumsum(per_step) - per_step

    def stop_point(i: int) -> tuple[float, float, float]:
        t = int(np.searchsorted(step_start, i, side="right")) - 1
        p = steps[t].lane_states[i - int(step_start[t])].stop_point
        return p.x, p.y, p.z

    return _signal_arrays(np.array(lanes_flat, dtype=np.int64), np.array(states_flat, dtype=np.int64),
                          np.array(per_step, dtype=np.int64), stop_point, lane_piece, origin, horizon)


def _lane_states_from_proto(steps, num_steps: int) -> tuple[list[int], list[int], list[int]]:
    """The general path, through the message objects: lane ids and states in step order, lane states per step."""
    lanes_flat: list[int] = []
    states_flat: list[int] = []
    per_step: list[int] = []
    for dms in steps[:num_steps] if len(steps) > num_steps else steps:
        lane_states = dms.lane_states
        per_step.append(len(lane_states))
        for ls in lane_states:
            lanes_flat.append(ls.lane)
            states_flat.append(ls.state)
    return lanes_flat, states_flat, per_step


def _signal_arrays(lane: np.ndarray, states: np.ndarray, per_step: np.ndarray, stop_point,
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
