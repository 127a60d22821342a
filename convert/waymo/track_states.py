"""Tracks: every ObjectState of a scenario as [A, N] arrays, decoded in bulk from the record bytes.

The full 61-byte state and the 13-byte invalid state (center_z, valid=false: what the real files write for an
invalid step) are read by fixed layouts; a state of another shape (another field order, fields left out) by a
layout learned from the first such record, with the proto's default for what is absent, and kept for every other
record of that shape. What no layout can read (an unknown field, a multi-byte varint, a repeated field split in two
runs) is read through the proto, so the fast path never changes a value, only the time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.convert.waymo.records import byte_records
from waymo_open_dataset.protos import scenario_pb2

# The canonical wire shape, in protobuf's own (field-number) order: ObjectState {2..4: doubles, 5..10: floats, 11:
# bool} = 59 bytes behind key 0x1a (Track field 3) + length. Records whose fields come in another order (allowed by
# protobuf, written by other serialisers) are decoded as fast by the layouts learned below.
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
# ObjectState key byte -> (field, numpy format, value bytes): every field the proto defines, each one byte of key.
_STATE_KEYS = {0x11: ("center_x", "<f8", 8), 0x19: ("center_y", "<f8", 8), 0x21: ("center_z", "<f8", 8),
               0x2D: ("length", "<f4", 4), 0x35: ("width", "<f4", 4), 0x3D: ("height", "<f4", 4),
               0x45: ("heading", "<f4", 4), 0x4D: ("velocity_x", "<f4", 4), 0x55: ("velocity_y", "<f4", 4),
               0x58: ("valid", "u1", 1)}
_MAX_STATE_LAYOUTS = 64  # learned layouts kept per process (a real file has a handful)
_NEW_LAYOUTS_PER_SCENARIO = 8  # records of another shape than those learned so far: learn at most this many
_FEW_CELLS_FRACTION = 8  # fewer pending cells than 1/8 of all: decode by index, else by a masked copy


@dataclass(frozen=True)
class _StateLayout:
    """The byte shape of one kind of ObjectState record: tag bytes at fixed columns of the 61-byte gathered row,
    and a structured dtype reading the fields it holds at their offsets (absent fields keep their default 0)."""

    columns: np.ndarray
    values: np.ndarray
    valid_column: int  # the valid flag's byte (must be 0 or 1), -1 when the record has none
    dtype: np.dtype

    def matches(self, rows: np.ndarray) -> np.ndarray:
        ok = (rows[:, self.columns] == self.values).all(axis=1)
        if self.valid_column >= 0:
            ok &= rows[:, self.valid_column] <= 1
        return ok


def _learn_state_layout(row: np.ndarray) -> _StateLayout | None:
    """The layout of the ObjectState record in `row` (its first 61 bytes), fields in any order; None for one the
    fast path cannot read (an unknown field, a multi-byte varint, a record longer than 61 bytes: the proto reads it).

    A field given twice is read from its last occurrence, as protobuf does.
    """
    length = int(row[1])
    if row[0] != 0x1A or length >= 0x80 or 2 + length > _STATE_BYTES:
        return None
    columns, values, offsets = [0, 1], [0x1A, length], {}
    pos, end, valid_column = 2, 2 + length, -1
    while pos < end:
        key = int(row[pos])
        spec = _STATE_KEYS.get(key)
        if spec is None:
            return None
        name, _, size = spec
        columns.append(pos)
        values.append(key)
        offsets[name] = pos + 1
        if name == "valid":
            valid_column = pos + 1
        pos += 1 + size
    if pos != end:
        return None
    names = [name for name in (*_STATE_FIELDS, "valid") if name in offsets]
    spec_of = {name: fmt for name, fmt, _ in _STATE_KEYS.values()}
    dtype = np.dtype({"names": names, "formats": [spec_of[n] for n in names], "offsets": [offsets[n] for n in names],
                      "itemsize": _STATE_BYTES})
    return _StateLayout(np.array(columns), np.array(values, dtype=np.uint8), valid_column, dtype)


_state_layouts: dict[tuple[int, ...], _StateLayout] = {}


def _decode_other_states(rows: np.ndarray, raw: np.ndarray, pending: np.ndarray,
                         out: dict[str, np.ndarray]) -> np.ndarray:
    """Decode the state records where `pending` (a mask over the flat cells of `out`) that are not in the canonical
    layout, with layouts learned from the records themselves; returns the mask of cells left for the proto.

    A record of a new shape costs one short Python walk; every other record of that shape is then decoded with it
    in bulk, in this scenario and the next ones (a serialiser writes all its records in one order).
    """
    for layout in list(_state_layouts.values()):
        if not pending.any():
            return pending
        pending = _apply_state_layout(layout, rows, raw, pending, out)
    unreadable = np.zeros_like(pending)
    for _ in range(_NEW_LAYOUTS_PER_SCENARIO):
        if not pending.any():
            break
        first = int(np.argmax(pending))
        layout = _learn_state_layout(rows[first])
        if layout is None:  # this record is for the proto; go on with the others
            unreadable[first] = True
            pending[first] = False
            continue
        if len(_state_layouts) < _MAX_STATE_LAYOUTS:
            _state_layouts[tuple(layout.columns.tolist()) + tuple(layout.values.tolist())] = layout
        pending = _apply_state_layout(layout, rows, raw, pending, out)
    return pending | unreadable


def _apply_state_layout(layout: _StateLayout, rows: np.ndarray, raw: np.ndarray, pending: np.ndarray,
                        out: dict[str, np.ndarray]) -> np.ndarray:
    """Decode the pending cells whose record has this layout; returns the cells still pending.

    Few cells (odd records in a canonical file) are gathered and assigned by index; many (a file written in
    another order) by a masked copy over all records, as the canonical layout is.
    """
    cells = np.flatnonzero(pending)
    if len(cells) * _FEW_CELLS_FRACTION < len(pending):
        hit = layout.matches(rows[cells])
        if not hit.any():
            return pending
        mine = cells[hit]
        decoded = raw[mine].view(layout.dtype)
        for name in layout.dtype.names:
            out[name].reshape(-1)[mine] = decoded[name].ravel()
        pending = pending.copy()
        pending[mine] = False
        return pending
    hit = pending & layout.matches(rows)
    if not hit.any():
        return pending
    decoded = raw.view(layout.dtype)
    for name in layout.dtype.names:
        np.copyto(out[name].reshape(-1), decoded[name], where=hit, casting="unsafe")
    return pending & ~hit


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


def track_arrays(proto: scenario_pb2.Scenario, buf_np: np.ndarray, track_pos: list[int],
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
    raw = byte_records(buf_np, _RAW_STATE)[np.maximum(flat, 0)]
    rows = raw.view(np.uint8).reshape(len(flat), _STATE_BYTES)
    full = (rows[:, _STATE_TAG_COLUMNS] == _STATE_TAG_VALUES).all(axis=1) & (rows[:, 60] <= 1) & (flat >= 0)
    short_invalid = (flat >= 0) & (rows[:, 1] == 11) & (rows[:, 2] == 0x21) & (rows[:, 11] == 0x58) & \
        (rows[:, 12] == 0)
    decoded = raw.view(_STATE_DTYPE).reshape(num_tracks, num_steps)
    full_cells = full.reshape(num_tracks, num_steps)
    for name in (*_STATE_FIELDS, "valid"):  # a masked copy: several times faster than a 2-D fancy assignment
        np.copyto(out[name], decoded[name], where=full_cells, casting="unsafe")
    other = (flat >= 0) & ~(full | short_invalid)
    if other.any():  # fields in another order, or fields left out: layouts learned from the records
        other = _decode_other_states(rows, raw, other, out)
    slow = np.flatnonzero(other | (flat < 0))
    if len(slow):
        _states_from_proto(tracks, slow, num_steps, out)
    return out


def _states_from_proto(tracks, cells: np.ndarray, num_steps: int, out: dict[str, np.ndarray]) -> None:
    """The general path, through the message objects (several times slower per state): what no layout could read."""
    for cell in cells.tolist():
        a, t = divmod(cell, num_steps)
        state = tracks[a].states[t]
        for name in _STATE_FIELDS:
            out[name][a, t] = getattr(state, name)
        out["valid"][a, t] = state.valid
