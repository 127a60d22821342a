"""Map: the scenario's map features -> schema map arrays (polylines, their attributes, typed edges).

In the order of `map_features` (a feature split at a gap gives consecutive polylines): lane -> LANE_CENTERLINE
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

Points are decoded in bulk from the record bytes (a MapPoint's three slots may hold x, y, z in any order); what is
read through the proto (ids, types, lane links) is read in one pass into flat lists, and links, gap splits and
edges are built with numpy.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.convert.waymo.records import byte_records, put_in_xyz_order, xyz_order
from smartpretrain.schema import EdgeType, LaneType, MarkType, PolylineType, RoadEdgeType
from waymo_open_dataset.protos import scenario_pb2

GAP_SPLIT_M = 5.0
MPH_TO_MPS = 0.44704
_POINT_BYTES = 29  # a MapPoint record: key, length, 27 bytes of x, y, z doubles
_RAW_POINT = np.dtype((np.void, _POINT_BYTES))

_LANE_TYPES = np.array([LaneType.NONE, LaneType.FREEWAY, LaneType.SURFACE_STREET, LaneType.BIKE], dtype=np.uint8)
_MARK_TYPES = np.array([MarkType.UNKNOWN, MarkType.DASHED_WHITE, MarkType.SOLID_WHITE, MarkType.DOUBLE_SOLID_WHITE,
                        MarkType.DASHED_YELLOW, MarkType.DOUBLE_DASH_YELLOW, MarkType.SOLID_YELLOW,
                        MarkType.DOUBLE_SOLID_YELLOW, MarkType.PASSING_DOUBLE_YELLOW], dtype=np.uint8)
_SUCC, _PRED = int(EdgeType.SUCCESSOR), int(EdgeType.PREDECESSOR)
_ROAD_EDGE_TYPES = np.array([RoadEdgeType.UNKNOWN, RoadEdgeType.BOUNDARY, RoadEdgeType.MEDIAN], dtype=np.uint8)

# MapFeature oneof field number -> (name, our type, field number of its points, is a polygon)
FEATURES = {
    3: ("lane", PolylineType.LANE_CENTERLINE, 8, False),
    4: ("road_line", PolylineType.ROAD_LINE, 2, False),
    5: ("road_edge", PolylineType.ROAD_EDGE, 2, False),
    7: ("stop_sign", PolylineType.STOP_SIGN, 2, False),
    8: ("crosswalk", PolylineType.CROSSWALK, 1, True),
    9: ("speed_bump", PolylineType.SPEED_BUMP, 1, True),
    10: ("driveway", PolylineType.DRIVEWAY, 1, True),
}
_FEATURE_NUMBER = {name: number for number, (name, *_rest) in FEATURES.items()}
POINTS_FIELD = {number: points for number, (_, _, points, _) in FEATURES.items()}


def _lookup(table: np.ndarray, values: np.ndarray, fallback: int) -> np.ndarray:
    """table[values] where a value indexes the table, `fallback` elsewhere (enum values newer than the table)."""
    inside = (values >= 0) & (values < len(table))
    return np.where(inside, table[np.where(inside, values, 0)], fallback).astype(np.uint8)


def _scan_features(features) -> dict[str, list]:
    """Everything read per feature through the proto, in one pass into flat lists.

    Kind, point count, id, type, speed limit, stop-sign position, and every link target with 7 counts per linked
    feature (`linked`: lanes and stop signs; one count per EdgeType, in EdgeType order, which is also the order
    links are listed in): the map is then built with numpy, because building link tuples feature by feature was
    most of a real scenario's time. What is left is mostly upb making a Python object for every lane neighbour and
    boundary segment; an empty repeated field is not iterated.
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
            counts.append(len(getattr(f, FEATURES[kind][0]).polygon))
        else:
            counts.append(0)
    return {"kinds": kinds, "counts": counts, "ids": ids, "sub_type": sub_type, "speed": speed,
            "targets": targets, "linked": linked, "link_counts": link_counts, "stops": stops}


def _feature_points(features, buf_np: np.ndarray, feature_pos: list[int],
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
        raw = byte_records(buf_np, _RAW_POINT)[starts]  # a void gather: much faster than one of the structured dtype
        rows = raw.view(np.uint8).reshape(len(starts), _POINT_BYTES)
        ok = (rows[:, 1] == 27) & (rows[:, 0] == np.repeat(buf_np[first[fast]], fc))
        field, order_ok = xyz_order(rows[:, 2:2 + 27])
        ok &= order_ok
        feature_ok = np.logical_and.reduceat(ok, fast_start)
        if not feature_ok.all():
            keep = np.repeat(feature_ok, fc)
            raw = raw[keep]
            field = field[keep] if field is not None and field.ndim == 2 else field
            fast[np.flatnonzero(fast)[~feature_ok]] = False
        if len(raw):  # x, y, z of each (contiguous) record as one [n,3] strided view; the copy is aligned
            decoded = np.ndarray((len(raw), 3), dtype="<f8", buffer=raw, offset=3, strides=(_POINT_BYTES, 9)).copy()
            if field is not None:
                decoded = put_in_xyz_order(decoded, field)
    other = np.flatnonzero(~fast & (counts > 0))
    if not len(other):
        return decoded
    extra = [(x, y, z) for _, x, y, z in stops]
    extra.extend(_points_from_proto(features, kinds, other[kinds[other] != 7]))
    # Row sources: decoded points in feature order, then stop signs (in order), then the proto-read features.
    other = np.concatenate([np.array([i for i, *_ in stops], dtype=np.int64), other[kinds[other] != 7]])
    source = np.zeros(n, dtype=np.int64)
    source[fast] = np.cumsum(counts[fast]) - counts[fast]
    source[other] = len(decoded) + np.cumsum(counts[other]) - counts[other]
    row = np.repeat(source - offsets[:-1], counts)
    row += np.arange(total)
    return np.take(np.concatenate([decoded, np.array(extra, dtype=np.float64).reshape(-1, 3)]), row, axis=0)


def _points_from_proto(features, kinds: np.ndarray, which: np.ndarray) -> list[tuple[float, float, float]]:
    """The general path, through the message objects: the points of the features no byte layout could read."""
    out: list[tuple[float, float, float]] = []
    for i in which.tolist():
        name, _, _, polygon = FEATURES[int(kinds[i])]
        message = getattr(features[i], name)
        out.extend([(p.x, p.y, p.z) for p in (message.polygon if polygon else message.polyline)])
    return out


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
    builder = MapBuilder()
    attributes = _attributes(kinds, sub_type, speed_mph)
    builder.extend(points, piece_counts, attributes.pop("polyline_type")[piece_feature], ids[piece_feature],
                   **{name: values[piece_feature] for name, values in attributes.items()})
    n_features, n_pieces = len(kept), len(piece_feature)
    first_piece = np.full(n_features, -1, dtype=np.int64)
    last_piece = np.full(n_features, -1, dtype=np.int64)
    last_piece[piece_feature] = np.arange(n_pieces)  # the last write per feature wins: its last piece
    first_piece[piece_feature[::-1]] = np.arange(n_pieces)[::-1]
    _link_split_pieces(builder, first_piece, last_piece)
    _link_features(builder, scan, keep, ids, first_piece, last_piece)
    arrays = builder.build(origin, config.map_spacing_m, config.map_tolerance_m)
    unique_ids, first_position = np.unique(ids, return_index=True)
    lanes = first_position[kinds[first_position] == 3]
    arrays["_lane_piece"] = dict(zip(ids[lanes].tolist(), first_piece[lanes].tolist()))
    return arrays


def _attributes(kinds: np.ndarray, sub_type: np.ndarray, speed_mph: np.ndarray) -> dict[str, np.ndarray]:
    """Per kept feature: its polyline type, lane / mark / road-edge type from the proto's enum, speed limit."""
    ptype = np.zeros(len(kinds), dtype=np.uint8)
    for number, (_, polyline_type, _, _) in FEATURES.items():
        ptype[kinds == number] = polyline_type
    return {
        "polyline_type": ptype,
        "lane_type": np.where(kinds == 3, _lookup(_LANE_TYPES, sub_type, LaneType.NONE), 0).astype(np.uint8),
        "mark_type": np.where(kinds == 4, _lookup(_MARK_TYPES, sub_type, MarkType.UNKNOWN), 0).astype(np.uint8),
        "road_edge_type": np.where(kinds == 5, _lookup(_ROAD_EDGE_TYPES, sub_type, RoadEdgeType.UNKNOWN),
                                   0).astype(np.uint8),
        "speed_limit_mps": np.where((kinds == 3) & (speed_mph > 0), speed_mph * MPH_TO_MPS,
                                    np.nan).astype(np.float32),
    }


def _link_split_pieces(builder: MapBuilder, first_piece: np.ndarray, last_piece: np.ndarray) -> None:
    """The pieces of a split feature follow each other: per feature, its SUCCESSOR chain, then its PREDECESSOR
    one."""
    split = np.flatnonzero(last_piece > first_piece)
    if len(split):
        chain = last_piece[split] - first_piece[split]
        row = np.repeat(np.arange(len(split)), 2 * chain)
        q = np.arange(len(row)) - np.repeat(np.cumsum(2 * chain) - 2 * chain, 2 * chain)
        is_pred = q >= chain[row]
        piece = first_piece[split][row] + q % chain[row]
        builder.link_typed(piece + is_pred, np.where(is_pred, _PRED, _SUCC), piece + 1 - is_pred)


def _link_features(builder: MapBuilder, scan: dict, keep: np.ndarray, ids: np.ndarray, first_piece: np.ndarray,
                   last_piece: np.ndarray) -> None:
    """The proto's links between features, as edges between their pieces (external where the target is absent)."""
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
