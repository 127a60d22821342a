"""Lane tokens from the shards' map: every lane centreline cut into pieces and each piece resampled to a fixed
number of points by arc length, as Forecast-MAE resamples each AV2 lane segment (20 points, av2's
`compute_midpoint_line`).

The shards hold centrelines resampled at the map spacing (1 m by default) and, on AV1 and WOMD, lanes far longer
than an AV2 lane segment; a centreline longer than `piece_m` is cut into equal pieces no longer than `piece_m`
(AV2's segments mostly stay whole at the default), so one token always covers a stretch of road of similar size.
Pure numpy, vectorised over all pieces: one interpolation along a global arc-length axis.

`official_lanes` (parity=official) takes the lanes as the official extractor does instead: one token per lane,
the midpoint line of its two boundaries where the map has them, av2's preselection around the focal agent.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.schema import EdgeType, PolylineType, Scenario


def lane_pieces(scenario: Scenario, points_per_piece: int, piece_m: float) -> np.ndarray:
    """float64 [M, points_per_piece, 2]: the scene-frame points of every lane-centreline piece."""
    offsets = scenario.polyline_offsets.astype(np.int64)
    lanes = np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE)
    lanes = lanes[offsets[lanes + 1] > offsets[lanes]]
    if lanes.size == 0:
        return np.zeros((0, points_per_piece, 2))
    xy = scenario.map_points[:, :2].astype(np.float64)
    starts, ends = offsets[lanes], offsets[lanes + 1]
    counts = ends - starts
    index = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)])
    pts = xy[index]
    owner = np.repeat(np.arange(lanes.size), counts)
    first = np.zeros(lanes.size, dtype=np.int64)
    first[1:] = np.cumsum(counts)[:-1]
    step = np.zeros(pts.shape[0])
    step[1:] = np.hypot(*(pts[1:] - pts[:-1]).T)
    step[first] = 0.0  # no step between the last point of one lane and the first of the next
    arc = np.cumsum(step)
    arc -= arc[first][owner]  # arc length from each lane's first point
    length = arc[first + counts - 1]
    pieces = np.maximum(1, np.ceil(length / piece_m - 1e-9).astype(np.int64))
    # Global arc axis: each lane's arcs shifted by the lengths before it plus a gap, so one np.interp serves all.
    shift = np.zeros(lanes.size)
    shift[1:] = np.cumsum(length + 1.0)[:-1]
    axis = arc + shift[owner]
    piece_lane = np.repeat(np.arange(lanes.size), pieces)
    piece_rank = np.arange(piece_lane.size) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    u = np.linspace(0.0, 1.0, points_per_piece)
    where = (piece_rank[:, None] + u[None, :]) / pieces[piece_lane][:, None] * length[piece_lane][:, None]
    where = where + shift[piece_lane][:, None]
    x = np.interp(where, axis, pts[:, 0])
    y = np.interp(where, axis, pts[:, 1])
    return np.stack([x, y], axis=-1)


# parity=official: av2's lane preselection resamples each boundary to this many points (WPT_INFINITY_NORM_INTERP_NUM)
PRESELECT_POINTS = 50


def resample_polylines(points: np.ndarray, offsets: np.ndarray, polylines: np.ndarray, count: int) -> np.ndarray:
    """float64 [len(polylines), count, d]: each polyline of `points` [N, d] resampled to `count` points equally
    spaced by chord length over its whole length, both end points kept (av2's `interp_arc`; a polyline without
    length repeats its first point). One interpolation along a global arc axis, as `lane_pieces`."""
    dims = points.shape[1]
    if polylines.size == 0:
        return np.zeros((0, count, dims))
    starts, counts = offsets[polylines], offsets[polylines + 1] - offsets[polylines]
    first = np.cumsum(counts) - counts
    owner = np.repeat(np.arange(polylines.size), counts)
    pts = points[np.arange(int(counts.sum())) - first[owner] + starts[owner]].astype(np.float64)
    step = np.zeros(pts.shape[0])
    step[1:] = np.linalg.norm(pts[1:] - pts[:-1], axis=1)
    step[first] = 0.0
    arc = np.cumsum(step)
    arc -= arc[first][owner]
    length = arc[first + counts - 1]
    shift = np.zeros(polylines.size)
    shift[1:] = np.cumsum(length + 1.0)[:-1]
    where = np.linspace(0.0, 1.0, count)[None, :] * length[:, None] + shift[:, None]
    axis = arc + shift[owner]
    return np.stack([np.interp(where, axis, pts[:, d]) for d in range(dims)], axis=-1)


def official_lanes(scenario: Scenario, centre: np.ndarray, radius: float, points_per_lane: int) -> np.ndarray:
    """parity=official: float64 [M, points_per_lane, 2] scene-frame points of the lanes the official extractor
    takes (Forecast-MAE's `get_lane_features`, av2's map API), in map order. A lane is its two boundaries' midpoint
    line (av2's `compute_midpoint_line`: each boundary resampled by chord length in 3-D, as av2 reads their xyz,
    then averaged) where the map links it to exactly one left and one right boundary of two or more points (AV2),
    else its centreline resampled by chord length (AV1, WOMD: their boundaries, where linked, are road lines that
    several lanes share piecewise).
    Kept: the lanes of which a point of a boundary resampled to 50 points in 2-D (the centreline where there is
    none) lies within `radius` of `centre` by the L∞ norm in the scene frame's axes (av2's
    `get_nearby_lane_segments`)."""
    offsets = scenario.polyline_offsets.astype(np.int64)
    sizes = np.diff(offsets)
    lanes = np.flatnonzero((scenario.polyline_type == PolylineType.LANE_CENTERLINE) & (sizes >= 1))
    if lanes.size == 0:
        return np.zeros((0, points_per_lane, 2))
    edges = scenario.edge_index.astype(np.int64).reshape(-1, 2)
    side = {}
    for kind in (EdgeType.LEFT_BOUNDARY, EdgeType.RIGHT_BOUNDARY):
        pick = (scenario.edge_type == kind) & (edges[:, 1] >= 0) & (edges[:, 1] < sizes.size)
        count = np.bincount(edges[pick, 0], minlength=sizes.size)
        target = np.full(sizes.size, -1, dtype=np.int64)
        target[edges[pick, 0]] = edges[pick, 1]
        side[kind] = np.where(count == 1, target, -1)[lanes]
    left, right = side[EdgeType.LEFT_BOUNDARY], side[EdgeType.RIGHT_BOUNDARY]
    bounded = (left >= 0) & (right >= 0)
    bounded[bounded] = (sizes[left[bounded]] >= 2) & (sizes[right[bounded]] >= 2)
    xyz, xy = scenario.map_points[:, :3], scenario.map_points[:, :2]
    out = np.empty((lanes.size, points_per_lane, 2))
    near = np.empty(lanes.size, dtype=bool)
    bounds = (left[bounded], right[bounded])
    mid = sum(resample_polylines(xyz, offsets, b, points_per_lane) for b in bounds) / 2.0
    out[bounded] = mid[..., :2]
    near[bounded] = np.logical_or(*(_within(resample_polylines(xy, offsets, b, PRESELECT_POINTS), centre, radius)
                                    for b in bounds))
    plain = lanes[~bounded]
    out[~bounded] = resample_polylines(xy, offsets, plain, points_per_lane)
    near[~bounded] = _within(resample_polylines(xy, offsets, plain, PRESELECT_POINTS), centre, radius)
    return out[near]


def _within(lines: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Bool [M]: some point of lines [M, P, 2] is closer than `radius` to `centre` by the L∞ norm."""
    return (np.abs(lines - centre).max(axis=-1) < radius).any(axis=-1)
