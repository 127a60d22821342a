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
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.lane_grid import boxes_near_points
from smartpretrain.convert.lyft.semantic_map import LyftMap, element_key
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.schema import EdgeType, PolylineType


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
    centerline_of = {lane: 3 * i for i, lane in enumerate(kept.tolist())}
    if len(kept):
        parts = [p for lane in kept.tolist() for p in (lyft_map.center[lane], lyft_map.left[lane],
                                                        lyft_map.right[lane])]
        per_lane = np.zeros((len(kept), 3), dtype=np.uint8)

        def lane_column(values: np.ndarray, column: int = 0, dtype=np.uint8, fill=0) -> np.ndarray:
            out = np.full((len(kept), 3), fill, dtype=dtype)
            out[:, column] = values[kept]
            return out.ravel()

        per_lane[:] = (PolylineType.LANE_CENTERLINE, PolylineType.LANE_BOUNDARY, PolylineType.LANE_BOUNDARY)
        marks = np.zeros((len(kept), 3), dtype=np.uint8)
        marks[:, 1], marks[:, 2] = lyft_map.left_mark[kept], lyft_map.right_mark[kept]
        builder.extend(np.concatenate(parts), [len(p) for p in parts], per_lane.ravel(),
                       np.repeat(lyft_map.lane_keys[kept], 3), lane_type=lane_column(lyft_map.lane_type),
                       mark_type=marks.ravel(), is_intersection=lane_column(lyft_map.is_intersection, dtype=bool),
                       turn_direction=lane_column(lyft_map.turn_direction),
                       has_traffic_control=lane_column(lyft_map.has_traffic_control, dtype=bool),
                       speed_limit_mps=lane_column(lyft_map.speed_limit, dtype=np.float32, fill=np.nan))
        first = 3 * np.arange(len(kept))
        builder.link(first, EdgeType.LEFT_BOUNDARY, first + 1)
        builder.link(first, EdgeType.RIGHT_BOUNDARY, first + 2)
    index_of = lyft_map.lane_index
    internal: list[tuple[int, int, int]] = []
    external: list[tuple[int, int, int]] = []
    for lane, src in centerline_of.items():
        for relation, target in lyft_map.links[lane]:
            dst = centerline_of.get(index_of.get(target, -1))
            if dst is None:
                external.append((src, int(relation), element_key(target)))
            else:
                internal.append((src, int(relation), dst))
    if internal:
        src, relation, dst = np.array(internal, dtype=np.int64).T
        builder.link_typed(src, relation, dst)
    if external:
        src, relation, target = np.array(external, dtype=np.int64).T
        builder.link_external_many(src, relation, target)
    if len(lyft_map.crosswalks):
        near = boxes_near_points(lyft_map.crosswalk_bbox, points_xy, radius)
        for c in np.flatnonzero(near).tolist():
            builder.add(lyft_map.crosswalks[c], PolylineType.CROSSWALK, int(lyft_map.crosswalk_keys[c]))
    kept_set = set(kept.tolist())
    for key, members, outline in zip(lyft_map.junction_keys.tolist(), lyft_map.junction_lanes,
                                     lyft_map.junction_outlines):
        if len(members) and kept_set.intersection(members.tolist()):
            builder.add(outline, PolylineType.DRIVABLE_AREA, int(key))
    return builder.build(origin, config.map_spacing_m, config.map_tolerance_m), centerline_of
