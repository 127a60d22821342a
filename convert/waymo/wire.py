"""Wire-format walking: where each track's states, each map feature's points and each step's signal states begin in
a Scenario record (positions only; values come from the proto or from the bulk decoders).

It runs once per record on the hot path, so the walks are written out inline (see `locate`).
"""

from __future__ import annotations

from smartpretrain.convert.waymo.map_features import POINTS_FIELD
from smartpretrain.convert.waymo.tfrecord import read_varint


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


def locate(buf: bytes) -> tuple[list[int], list[int], list[int]]:
    """Flat position lists: (first state key, payload end) per track, (oneof number, first point key, payload end)
    per feature, and (payload start, end) per dynamic map state.

    -1 where not found; the lists follow the proto's order of tracks, map_features and dynamic_map_states. The
    walk over the record's fields is written out inline (no per-field tuples), and so are the two-byte lengths
    (nearly every track, feature and state), which took a third off the walk's time (bench/README.md); each
    feature's own fields are walked by `_feature_points`.
    """
    tracks: list[int] = []
    features: list[int] = []
    signals: list[int] = []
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
            if number == 8:  # a MapFeature
                features += _feature_points(buf, start, pos)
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


def _feature_points(buf: bytes, sub: int, end: int, points_field: dict[int, int] = POINTS_FIELD
                    ) -> tuple[int, int, int]:
    """(oneof number, first point key, payload end) of the MapFeature in buf[sub:end]: its (last) known oneof and
    that one's first point; (0, -1, -1) when it has none."""
    kind, first, kind_end = 0, -1, -1
    while sub < end:
        sub_key_pos = sub
        sub_key = buf[sub]
        sub += 1
        if sub_key >= 0x80:
            sub_key, sub = read_varint(buf, sub_key_pos, end)
        sub_wire = sub_key & 7
        if sub_wire == 2:
            sub_size = buf[sub]
            sub += 1
            if sub_size >= 0x80:
                if sub < end and buf[sub] < 0x80:
                    sub_size = (sub_size & 0x7F) | (buf[sub] << 7)
                    sub += 1
                else:
                    sub_size, sub = read_varint(buf, sub - 1, end)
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
    return kind, first, kind_end
