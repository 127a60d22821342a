"""The part of the city map around one scenario, as schema polylines with typed edges.

Kept: every lane whose bounding box lies within `--map-radius` of an agent position up to the current step (so the
future does not shape the map, as in the AV1 reader), every crosswalk likewise, and every junction that a kept lane
belongs to. Polylines, in this order: per kept lane its centreline (LANE_CENTERLINE: lane type, intersection, turn,
traffic control, speed limit), left and right boundary (LANE_BOUNDARY with their mark type, linked from the
centreline by LEFT_BOUNDARY / RIGHT_BOUNDARY); each crosswalk (CROSSWALK, closed); each junction as the closed
convex outline of all its lanes' boundaries (DRIVABLE_AREA: the map gives junctions no outline of their own).
Lane links (SUCCESSOR = lanes_ahead, PREDECESSOR = their inverse, LEFT/RIGHT_NEIGHBOR = the lane changes) join
centrelines; links to lanes the crop left out are external edges by source id.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.argoverse1.lane_grid import boxes_near_points
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.lyft.semantic_map import LyftMap, element_key
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.schema import EdgeType, PolylineType


def convex_outline(points: np.ndarray) -> np.ndarray:
    """Closed convex hull [n+1, 3] of points [k, 3] in x, y (Andrew's monotone chain), z of the hull vertices."""
    order = np.lexsort((points[:, 1], points[:, 0]))
    pts = points[order]
    _, first = np.unique(pts[:, :2], axis=0, return_index=True)
    pts = pts[np.sort(first)]
    if len(pts) < 3:
        return np.concatenate([pts, pts[:1]])

    def chain(seq: np.ndarray) -> list[int]:
        hull: list[int] = []
        for i in range(len(seq)):
            while len(hull) >= 2:
                a, b = seq[hull[-2], :2], seq[hull[-1], :2]
                if (b[0] - a[0]) * (seq[i, 1] - a[1]) - (b[1] - a[1]) * (seq[i, 0] - a[0]) > 0:
                    break
                hull.pop()
            hull.append(i)
        return hull

    lower = chain(pts)
    upper = [len(pts) - 1 - i for i in chain(pts[::-1])]
    ring = pts[lower[:-1] + upper[:-1]]
    return np.concatenate([ring, ring[:1]])


def lanes_near(lyft_map: LyftMap, points_xy: np.ndarray, radius: float) -> np.ndarray:
    candidates = lyft_map.grid.candidates(points_xy, radius)
    if not len(candidates):
        return candidates
    return candidates[boxes_near_points(lyft_map.lane_bbox[candidates], points_xy, radius)]


def crop_map(lyft_map: LyftMap, points_xy: np.ndarray, radius: float, origin: np.ndarray, config: ConvertConfig
             ) -> tuple[dict[str, np.ndarray], dict[int, int]]:
    """(schema map arrays, map lane index -> its centreline's polyline index) around the points."""
    kept = lanes_near(lyft_map, points_xy, radius)
    builder = MapBuilder()
    centerline_of: dict[int, int] = {}
    for lane in kept.tolist():
        parts = (lyft_map.center[lane], lyft_map.left[lane], lyft_map.right[lane])
        key = int(lyft_map.lane_keys[lane])
        first = builder.extend(np.concatenate(parts), [len(p) for p in parts],
                               np.array([PolylineType.LANE_CENTERLINE, PolylineType.LANE_BOUNDARY,
                                         PolylineType.LANE_BOUNDARY], dtype=np.uint8), [key] * 3,
                               lane_type=[lyft_map.lane_type[lane], 0, 0],
                               mark_type=[0, lyft_map.left_mark[lane], lyft_map.right_mark[lane]],
                               is_intersection=[lyft_map.is_intersection[lane], False, False],
                               turn_direction=[lyft_map.turn_direction[lane], 0, 0],
                               has_traffic_control=[lyft_map.has_traffic_control[lane], False, False],
                               speed_limit_mps=[lyft_map.speed_limit[lane], np.nan, np.nan])[0]
        centerline_of[lane] = int(first)
        builder.link(first, EdgeType.LEFT_BOUNDARY, first + 1)
        builder.link(first, EdgeType.RIGHT_BOUNDARY, first + 2)
    index_of = {lane_id: i for i, lane_id in enumerate(lyft_map.lane_ids)}
    for lane, src in centerline_of.items():
        for relation, target in lyft_map.links[lane]:
            dst = centerline_of.get(index_of.get(target, -1))
            if dst is None:
                builder.link_external(src, relation, element_key(target))
            else:
                builder.link(src, relation, dst)
    if len(lyft_map.crosswalks):
        near = boxes_near_points(lyft_map.crosswalk_bbox, points_xy, radius)
        for c in np.flatnonzero(near).tolist():
            builder.add(lyft_map.crosswalks[c], PolylineType.CROSSWALK, int(lyft_map.crosswalk_keys[c]))
    kept_set = set(kept.tolist())
    for key, members in zip(lyft_map.junction_keys.tolist(), lyft_map.junction_lanes):
        if len(members) and kept_set.intersection(members.tolist()):
            points = np.concatenate([p for m in members.tolist() for p in (lyft_map.left[m], lyft_map.right[m])])
            builder.add(convex_outline(points), PolylineType.DRIVABLE_AREA, int(key))
    return builder.build(origin, config.map_spacing_m, config.map_tolerance_m), centerline_of
