"""QCNet's map polygons from the schema's typed polylines and edges, the same rules for every dataset.

QCNet's map is a set of polygons, each a bag of points (point → polygon attention) with a pose (position and
orientation), and a polygon graph whose edges carry a lane relation (polygon → polygon attention). The official
preprocessing builds them from AV2's lane segments and crossings; here they are read from what the schema holds,
so a map gives the model whatever it has:

- A lane polygon per LANE_CENTERLINE polyline. Pose = its first point and the direction of its first segment.
  Points = the start of every segment of its centreline (side CENTER, point type CENTERLINE) and of every boundary
  the schema links to it by a LEFT_BOUNDARY / RIGHT_BOUNDARY edge (side LEFT / RIGHT, point type = the boundary's
  mark type, or ROAD_EDGE for a road edge). A boundary may be a long road line shared by many lanes (WOMD), so only
  its segments starting within `max_boundary_offset_m` of the lane's centreline are the lane's (under both parity
  modes: an AV2 lane's own boundaries lie within it, so every segment stays, as in the official code). Polygon type from
  the lane type (bike, bus, else vehicle), intersection flag from `is_intersection`.
- Two polygons per CROSSWALK, one per walking direction, built as the official preprocessing builds them from a
  crossing's two long edges (crosswalk.py): at the midpoint of the edges' starts heading to the midpoint of their
  ends, and back; points = both edges (point type CROSSWALK, sides LEFT / RIGHT as seen walking that way) and a
  centre line between them (CENTERLINE, side CENTER); polygon type PEDESTRIAN, intersection "none". All forward
  polygons come after the lanes, then all backward ones (the official order).
- Typed polygon edges from the schema's edges between two centrelines (PREDECESSOR, SUCCESSOR, LEFT_NEIGHBOR,
  RIGHT_NEIGHBOR): the message goes from the related lane to the lane that names it, typed with the relation.
  Untyped edges come from the radius graph in the model.
- Point order inside a lane polygon: centreline, then its boundaries (`parity="project"`); left boundary, right
  boundary, centreline (`parity="official"`, the official order; the model does not depend on it).
- Everything else (drivable areas, stop signs, speed bumps, driveways, unattached road lines) QCNet does not read.
  A centreline of one point has no direction and is left out, as is a crossing outline with fewer than four
  corners (no two edges).

So AV2 gives lane polygons with both boundaries and crossings; AV1 gives centreline-only lanes with their four lane
relations and no crossings; WOMD gives lanes with the road lines and road edges its boundary links name, crossings
and lane relations. Nothing here depends on the dataset's name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.schema import EdgeType, LaneType, MarkType, PolylineType, Scenario
from smartpretrain.train.backbones.parity import DEFAULT_PARITY, check_parity
from smartpretrain.train.backbones.qcnet.crosswalk import crossing, split_outline

# Point types: the schema's mark types, then three of QCNet's own.
POINT_ROAD_EDGE = len(MarkType)
POINT_CROSSWALK = POINT_ROAD_EDGE + 1
POINT_CENTERLINE = POINT_ROAD_EDGE + 2
NUM_POINT_TYPES = POINT_CENTERLINE + 1
SIDE_LEFT, SIDE_RIGHT, SIDE_CENTER = 0, 1, 2
NUM_SIDES = 3
POLYGON_VEHICLE, POLYGON_BIKE, POLYGON_BUS, POLYGON_PEDESTRIAN = 0, 1, 2, 3
NUM_POLYGON_TYPES = 4
INTERSECTION_NO, INTERSECTION_YES, INTERSECTION_NONE = 0, 1, 2
NUM_INTERSECTION = 3
# Polygon relations: 0 = none (radius edges), then the lane relations (edge type of the schema + 1).
LANE_RELATIONS = (EdgeType.PREDECESSOR, EdgeType.SUCCESSOR, EdgeType.LEFT_NEIGHBOR, EdgeType.RIGHT_NEIGHBOR)
NUM_RELATIONS = len(LANE_RELATIONS) + 1


@dataclass
class MapPolygons:
    """L polygons, P points (each belonging to one polygon) and E typed polygon edges, in the scene frame."""

    position: np.ndarray  # float32 [L, 2]
    orientation: np.ndarray  # float32 [L]
    polygon_type: np.ndarray  # int64 [L]
    intersection: np.ndarray  # int64 [L]
    point_position: np.ndarray  # float32 [P, 2] segment start
    point_orientation: np.ndarray  # float32 [P] segment direction
    point_magnitude: np.ndarray  # float32 [P] segment length
    point_type: np.ndarray  # int64 [P]
    point_side: np.ndarray  # int64 [P]
    point_polygon: np.ndarray  # int64 [P] polygon of each point
    edge_index: np.ndarray  # int64 [2, E] (source polygon, destination polygon)
    edge_type: np.ndarray  # int64 [E] relation (1..4)


def _segments(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start points [n-1, 2] and vectors [n-1, 2] of a polyline's segments."""
    return points[:-1], points[1:] - points[:-1]


def _near(starts: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Which of `starts` lie within `radius` of some point of `centre`."""
    d2 = ((starts[:, None, :] - centre[None, :, :]) ** 2).sum(-1)
    return (d2 <= radius * radius).any(axis=1)


def _polygon_type(lane_type: int) -> int:
    if lane_type == LaneType.BIKE:
        return POLYGON_BIKE
    if lane_type == LaneType.BUS:
        return POLYGON_BUS
    return POLYGON_VEHICLE


class _Builder:
    """Polygons and their points in the order they are added (a point belongs to the latest polygon)."""

    def __init__(self) -> None:
        self.pose_xy: list[np.ndarray] = []
        self.pose_theta: list[float] = []
        self.pl_type: list[int] = []
        self.pl_int: list[int] = []
        self.pt_xy: list[np.ndarray] = []
        self.pt_vec: list[np.ndarray] = []
        self.pt_type: list[np.ndarray] = []
        self.pt_side: list[np.ndarray] = []
        self.pt_poly: list[np.ndarray] = []

    def polygon(self, xy: np.ndarray, theta: float, polygon_type: int, intersection: int) -> int:
        self.pose_xy.append(xy)
        self.pose_theta.append(theta)
        self.pl_type.append(polygon_type)
        self.pl_int.append(intersection)
        return len(self.pose_xy) - 1

    def points(self, starts: np.ndarray, vectors: np.ndarray, point_type: int, side: int) -> None:
        self.pt_xy.append(starts)
        self.pt_vec.append(vectors)
        self.pt_type.append(np.broadcast_to(np.asarray(point_type, dtype=np.int64), (len(starts),)))
        self.pt_side.append(np.full(len(starts), side, dtype=np.int64))
        self.pt_poly.append(np.full(len(starts), len(self.pose_xy) - 1, dtype=np.int64))

    def walk(self, start: np.ndarray, end: np.ndarray, lines: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """One walking direction of a crossing: pose at `start` towards `end`; `lines` = (left, right, centre)."""
        self.polygon(start[:2], np.arctan2(end[1] - start[1], end[0] - start[0]), POLYGON_PEDESTRIAN,
                     INTERSECTION_NONE)
        for line, point_type, side in zip(lines, (POINT_CROSSWALK, POINT_CROSSWALK, POINT_CENTERLINE),
                                          (SIDE_LEFT, SIDE_RIGHT, SIDE_CENTER)):
            self.points(*_segments(line[:, :2]), point_type, side)

    def build(self, src: list[int], dst: list[int], rel: list[int]) -> MapPolygons:
        def cat(parts: list[np.ndarray], shape: tuple[int, ...], dtype: type) -> np.ndarray:
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype=dtype)

        vec = cat(self.pt_vec, (0, 2), np.float64)
        return MapPolygons(
            position=np.asarray(self.pose_xy, dtype=np.float32).reshape(-1, 2),
            orientation=np.asarray(self.pose_theta, dtype=np.float32),
            polygon_type=np.asarray(self.pl_type, dtype=np.int64),
            intersection=np.asarray(self.pl_int, dtype=np.int64),
            point_position=cat(self.pt_xy, (0, 2), np.float32),
            point_orientation=np.arctan2(vec[:, 1], vec[:, 0]).astype(np.float32),
            point_magnitude=np.hypot(vec[:, 0], vec[:, 1]).astype(np.float32),
            point_type=cat(self.pt_type, (0,), np.int64),
            point_side=cat(self.pt_side, (0,), np.int64),
            point_polygon=cat(self.pt_poly, (0,), np.int64),
            edge_index=np.asarray([src, dst], dtype=np.int64).reshape(2, -1),
            edge_type=np.asarray(rel, dtype=np.int64),
        )


def _crossings(scenario: Scenario, builder: _Builder) -> None:
    """Every crossing start → end, then every crossing again end → start (the official order)."""
    offsets = scenario.polyline_offsets.astype(np.int64)
    crossings = []
    for k in np.flatnonzero(scenario.polyline_type == PolylineType.CROSSWALK):
        sides = split_outline(scenario.map_points[offsets[k]:offsets[k + 1]].astype(np.float64))
        if sides is not None:
            crossings.append(crossing(*sides))
    for walk in crossings:
        builder.walk(walk.start, walk.end, (walk.left, walk.right, walk.centre))
    for walk in crossings:
        builder.walk(walk.end, walk.start, (walk.right[::-1], walk.left[::-1], walk.centre[::-1]))


def map_polygons(scenario: Scenario, max_boundary_offset_m: float = 5.0,
                 parity: str = DEFAULT_PARITY) -> MapPolygons:
    """The scenario's map as QCNet polygons (module doc for every rule)."""
    official_order = check_parity(parity, "qcnet") == "official"
    points_xy = scenario.map_points[:, :2].astype(np.float64)
    offsets = scenario.polyline_offsets.astype(np.int64)
    kinds = scenario.polyline_type
    lines = [points_xy[offsets[k]:offsets[k + 1]] for k in range(kinds.size)]
    edges = scenario.edge_index.astype(np.int64).reshape(-1, 2)
    etypes = scenario.edge_type.astype(np.int64)
    boundaries: dict[int, list[tuple[int, int]]] = {}
    for (src, dst), kind in zip(edges, etypes):
        if kind in (EdgeType.LEFT_BOUNDARY, EdgeType.RIGHT_BOUNDARY) and kinds[src] == PolylineType.LANE_CENTERLINE:
            side = SIDE_LEFT if kind == EdgeType.LEFT_BOUNDARY else SIDE_RIGHT
            boundaries.setdefault(int(src), []).append((int(dst), side))

    builder = _Builder()
    lane_polygon: dict[int, int] = {}
    for k in np.flatnonzero(kinds == PolylineType.LANE_CENTERLINE):
        centre = lines[k]
        if len(centre) < 2:
            continue
        starts, vectors = _segments(centre)
        lane_polygon[int(k)] = builder.polygon(centre[0], np.arctan2(vectors[0, 1], vectors[0, 0]),
                                               _polygon_type(int(scenario.lane_type[k])),
                                               INTERSECTION_YES if scenario.is_intersection[k] else INTERSECTION_NO)
        if not official_order:
            builder.points(starts, vectors, POINT_CENTERLINE, SIDE_CENTER)
        linked = boundaries.get(int(k), [])
        for b, side in sorted(linked, key=lambda item: item[1]) if official_order else linked:
            if len(lines[b]) < 2:
                continue
            b_starts, b_vectors = _segments(lines[b])
            keep = _near(b_starts, centre, max_boundary_offset_m)
            point_type = POINT_ROAD_EDGE if kinds[b] == PolylineType.ROAD_EDGE else int(scenario.mark_type[b])
            builder.points(b_starts[keep], b_vectors[keep], point_type, side)
        if official_order:
            builder.points(starts, vectors, POINT_CENTERLINE, SIDE_CENTER)
    _crossings(scenario, builder)

    src, dst, rel = [], [], []
    for (a, b), kind in zip(edges, etypes):
        if kind in LANE_RELATIONS and int(a) in lane_polygon and int(b) in lane_polygon:
            # schema: b is the <relation> of a; the message goes from b to a
            src.append(lane_polygon[int(b)])
            dst.append(lane_polygon[int(a)])
            rel.append(LANE_RELATIONS.index(kind) + 1)
    return builder.build(src, dst, rel)
