"""A simulated junction written as an INTERACTION map: a lanelet2 map built with lanelet2's own classes and saved
with `lanelet2.io.write` under the dataset's projector (UTM at origin 0, 0), so nodes are lat/lon as in the real
files.

What lanelet2 needs for the reader to see what the simulator meant: lanelets that follow each other share their
bounds' end points (the routing graph links them only then), neighbouring lanelets share one line string (used
inverted by a lanelet of the other direction), and the line strings carry lanelet2's type/subtype/color tags for
the simulator's painted marks. So shared geometry is merged into one point / one line string here. Kerbs are the
drivable area's outline, cut where it crosses the road at the map's ends, as standalone `curbstone` lines.
"""

from __future__ import annotations

import math
from pathlib import Path

import lanelet2
import numpy as np
from lanelet2.core import AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d
from smartpretrain.convert.interaction.lanelet_map import projector
from smartpretrain.convert.sample import SceneLane
from smartpretrain.convert.sample.painted_lines import kerb_pieces
from smartpretrain.convert.sample.road_network import RoadNetwork

FIRST_ID = 1000  # the real maps number their nodes from 1000
_MERGE_M = 0.005  # points closer than this are one node
_SNAP_M = 0.5  # a lane's bound end this close to its successor's bound start is moved onto it
_SUBTYPES = {"VEHICLE": "road", "BUS": "bus_lane", "BIKE": "bicycle_lane"}
_MARK_TAGS: dict[str, dict[str, str]] = {  # AV2 mark names (the simulator's) -> lanelet2 line tags
    "NONE": {"type": "virtual"},
    "DASHED_WHITE": {"type": "line_thin", "subtype": "dashed"},
    "SOLID_WHITE": {"type": "line_thin", "subtype": "solid"},
    "DOUBLE_SOLID_WHITE": {"type": "line_thin", "subtype": "solid_solid"},
    "DASHED_YELLOW": {"type": "line_thin", "subtype": "dashed", "color": "yellow"},
    "SOLID_YELLOW": {"type": "line_thin", "subtype": "solid", "color": "yellow"},
    "DOUBLE_SOLID_YELLOW": {"type": "line_thick", "subtype": "solid_solid", "color": "yellow"},
    "DASH_SOLID_YELLOW": {"type": "line_thin", "subtype": "dashed_solid", "color": "yellow"},
    "SOLID_DASH_YELLOW": {"type": "line_thin", "subtype": "solid_dashed", "color": "yellow"},
}


class _Builder:
    """Points and line strings merged by position, with one id sequence for every primitive (lanelet2's)."""

    def __init__(self) -> None:
        self.next_id = FIRST_ID
        self.cells: dict[tuple[int, int], list[Point3d]] = {}
        self.lines: dict[tuple[int, ...], LineString3d] = {}

    def take_id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def point(self, x: float, y: float) -> Point3d:
        cx, cy = math.floor(x / (2 * _MERGE_M)), math.floor(y / (2 * _MERGE_M))
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for p in self.cells.get((cx + dx, cy + dy), ()):
                    if math.hypot(p.x - x, p.y - y) < _MERGE_M:
                        return p
        p = Point3d(self.take_id(), x, y, 0.0)
        self.cells.setdefault((cx, cy), []).append(p)
        return p

    def line(self, xy: np.ndarray, tags: dict[str, str]):
        """The line string through these points, a new one or (possibly inverted) an existing one."""
        points = [self.point(float(x), float(y)) for x, y in xy]
        points = [p for i, p in enumerate(points) if i == 0 or p.id != points[i - 1].id]
        key = tuple(p.id for p in points)
        if key in self.lines:
            return self.lines[key]
        if key[::-1] in self.lines:
            return self.lines[key[::-1]].invert()
        line = LineString3d(self.take_id(), points, AttributeMap(tags))
        self.lines[key] = line
        return line


def _snapped_bounds(lanes: list[SceneLane], offset: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each lane's (left, right) bound in map coordinates, a junction connector's ends moved onto the bound ends of
    the straight lanes it joins (those are shared with the neighbouring lanes and stay as they are)."""
    bounds = {lane.lane_id: [lane.left_boundary[:, :2] + offset, lane.right_boundary[:, :2] + offset]
              for lane in lanes}
    by_id = {lane.lane_id: lane for lane in lanes}
    for lane in lanes:
        for successor in (s for s in lane.successors if s in by_id):
            if lane.is_intersection == by_id[successor].is_intersection:
                continue
            for side in (0, 1):
                mine, theirs = bounds[lane.lane_id][side], bounds[successor][side]
                if np.hypot(*(mine[-1] - theirs[0])) < _SNAP_M:
                    if lane.is_intersection:
                        mine[-1] = theirs[0]
                    else:
                        theirs[0] = mine[-1]
    return [(bounds[lane.lane_id][0], bounds[lane.lane_id][1]) for lane in lanes]


def build_map(net: RoadNetwork, offset: np.ndarray) -> LaneletMap:
    """The junction's lanes, crosswalks and kerbs as a lanelet2 map (module doc), `offset` added."""
    builder = _Builder()
    lanelet_map = LaneletMap()
    for lane, (left, right) in zip(net.lanes, _snapped_bounds(net.lanes, offset)):
        tags = {"type": "lanelet", "subtype": _SUBTYPES[lane.lane_type], "location": "urban", "one_way": "yes"}
        if lane.lane_type != "BIKE":
            tags["speed_limit"] = "40 km/h"
        lanelet_map.add(Lanelet(builder.take_id(), builder.line(left, _MARK_TAGS[lane.left_mark]),
                                builder.line(right, _MARK_TAGS[lane.right_mark]), AttributeMap(tags)))
    for crossing in net.crosswalks:
        edges = [builder.line(edge[:, :2] + offset, {"type": "pedestrian_marking"})
                 for edge in (crossing.edge1, crossing.edge2)]
        lanelet_map.add(Lanelet(builder.take_id(), edges[0], edges[1],
                                AttributeMap({"type": "lanelet", "subtype": "crosswalk", "location": "urban"})))
    if net.areas:
        for piece in kerb_pieces(net.areas[0].outline[:, :2], net.lanes):
            lanelet_map.add(builder.line(piece + offset, {"type": "curbstone", "subtype": "low"}))
    return lanelet_map


def write_map(path: Path, net: RoadNetwork, offset: np.ndarray) -> Path:
    """Write the junction as `path` (an .osm file) in the dataset's projection."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lanelet2.io.write(str(path), build_map(net, offset), projector())
    return path
