"""Simulated scenes' maps as one Lyft semantic map (`MapFragment`), stored the way the real map stores them.

Each lane is a `Lane` element with its own GeoFrame (origin: its first centreline point, bearing 0, no altitude)
and both boundaries as centimetre deltas in it (geo.py's inverse), lanes_ahead = its successors in the map, lane
changes = its same-direction neighbours, an access restriction for bus and bike lanes, the divider types of its
marks, and for junction lanes the junction as parent and their turn. Each traffic-controlled approach lane gets one
traffic light with a red, a yellow and a green face (`traffic_controls` names the light and its faces), each
junction a `Junction` element (its lanes and lights), each crossing a crosswalk polygon. Element ids are short
strings, like the real map's, unique over the sample.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.lyft import road_network as rn
from smartpretrain.convert.lyft.geo import world_to_local_frame
from smartpretrain.convert.sample import Scene, SceneLane

_ALPHABET = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/"
_DIVIDERS = {"NONE": "NONE", "UNKNOWN": "UNKNOWN", "SOLID_WHITE": "SINGLE_WHITE_SOLID",
             "DASHED_WHITE": "SINGLE_WHITE_DASHED", "SOLID_YELLOW": "SINGLE_YELLOW_SOLID",
             "DASHED_YELLOW": "SINGLE_YELLOW_DASHED", "DOUBLE_SOLID_YELLOW": "DOUBLE_YELLOW_SOLID",
             "DOUBLE_SOLID_WHITE": "DOUBLE_WHITE_SOLID"}
# (AV2 mark, side 0 left / 1 right) -> Lyft's two-line divider (far and near line from the lane's view)
_SIDED = {("SOLID_DASH_YELLOW", 0): "DOUBLE_YELLOW_SOLID_FAR_DASHED_NEAR",
          ("DASH_SOLID_YELLOW", 1): "DOUBLE_YELLOW_SOLID_FAR_DASHED_NEAR",
          ("DASH_SOLID_YELLOW", 0): "DOUBLE_YELLOW_DASHED_FAR_SOLID_NEAR",
          ("SOLID_DASH_YELLOW", 1): "DOUBLE_YELLOW_DASHED_FAR_SOLID_NEAR"}
_TURNS = {"LEFT": "LEFT", "RIGHT": "RIGHT", "NONE": "THROUGH"}
FACE_COLORS = ("red", "yellow", "green")


def element_id(number: int) -> bytes:
    """A short id (base64 letters, 4 or more), like the real map's element ids."""
    text = ""
    while True:
        number, digit = divmod(number, 64)
        text = _ALPHABET[digit] + text
        if not number and len(text) >= 4:
            return text.encode()


class MapWriter:
    """Collects the map elements of every scene written into one fragment."""

    def __init__(self, world_to_ecef: np.ndarray, first_id: int = 0) -> None:
        self.world_to_ecef = world_to_ecef
        self.fragment = rn.MapFragment(name="smartpretrain sample")
        self._next = first_id

    def _new_id(self) -> bytes:
        self._next += 1
        return element_id(self._next)

    def _frame_and_deltas(self, target, points_world: np.ndarray) -> tuple[list[int], list[int], list[int]]:
        """Set `target` (a GeoFrame) at the first point; the points as centimetre deltas in it."""
        lat_e7, lng_e7, to_local = world_to_local_frame(points_world[0], self.world_to_ecef)
        target.origin.lat_e7, target.origin.lng_e7 = lat_e7, lng_e7
        local = points_world @ to_local[:3, :3].T + to_local[:3, 3]
        cm = np.round(local * 100.0).astype(np.int64)
        deltas = np.diff(cm, axis=0, prepend=np.zeros((1, 3), dtype=np.int64))
        return deltas[:, 0].tolist(), deltas[:, 1].tolist(), deltas[:, 2].tolist()

    @staticmethod
    def _boundary(boundary, points: np.ndarray, to_local: np.ndarray) -> None:
        local = points @ to_local[:3, :3].T + to_local[:3, 3]
        cm = np.round(local * 100.0).astype(np.int64)
        deltas = np.diff(cm, axis=0, prepend=np.zeros((1, 3), dtype=np.int64))
        boundary.vertex_deltas_x_cm.extend(deltas[:, 0].tolist())
        boundary.vertex_deltas_y_cm.extend(deltas[:, 1].tolist())
        boundary.vertex_deltas_z_cm.extend(deltas[:, 2].tolist())

    def add_scene(self, scene: Scene, offset: np.ndarray) -> dict[int, list[bytes]]:
        """Add one scene's map (world = local + `offset`); returns the traffic light of each controlled lane id
        as [light id, red, yellow, green face ids], for the frames' face rows."""
        ids = {lane.lane_id: self._new_id() for lane in scene.lanes}
        junction_id = self._new_id() if any(lane.is_intersection for lane in scene.lanes) else b""
        lights: dict[int, list[bytes]] = {}
        for lane in scene.lanes:
            if lane.has_traffic_control:
                lights[lane.lane_id] = [self._new_id() for _ in range(4)]
        for lane in scene.lanes:
            self._add_lane(lane, ids, junction_id, lights.get(lane.lane_id), offset)
        for light in lights.values():
            self._add_light(light)
        for crossing in scene.crosswalks:
            element = self.fragment.elements.add()
            element.id.id = self._new_id()
            tce = element.element.traffic_control_element
            tce.pedestrian_crosswalk.SetInParent()
            outline = np.concatenate([crossing.edge1, crossing.edge2[::-1]]) + offset
            dx, dy, dz = self._frame_and_deltas(tce.geo_frame, outline)
            tce.points_x_deltas_cm.extend(dx)
            tce.points_y_deltas_cm.extend(dy)
            tce.points_z_deltas_cm.extend(dz)
            tce.geometry_type = 4  # POLYGON
        if junction_id:
            element = self.fragment.elements.add()
            element.id.id = junction_id
            junction = element.element.junction
            junction.is_non_trivial_intersection = True
            junction.lanes.extend(_global_ids(ids[lane.lane_id] for lane in scene.lanes if lane.is_intersection))
            junction.traffic_control_elements.extend(_global_ids(light[0] for light in lights.values()))
        return lights

    def _add_lane(self, lane: SceneLane, ids: dict[int, bytes], junction_id: bytes, light: list[bytes] | None,
                  offset: np.ndarray) -> None:
        element = self.fragment.elements.add()
        element.id.id = ids[lane.lane_id]
        record = element.element.lane
        lat_e7, lng_e7, to_local = world_to_local_frame(lane.centerline[0] + offset, self.world_to_ecef)
        record.geo_frame.origin.lat_e7, record.geo_frame.origin.lng_e7 = lat_e7, lng_e7
        for side, (boundary, points, mark) in enumerate(((record.left_boundary, lane.left_boundary, lane.left_mark),
                                                         (record.right_boundary, lane.right_boundary,
                                                          lane.right_mark))):
            self._boundary(boundary, points + offset, to_local)
            divider = _SIDED.get((mark, side)) or _DIVIDERS.get(mark, "UNKNOWN")
            boundary.divider_type.append(rn.DIVIDER_TYPES.index(divider))
        record.lanes_ahead.extend(_global_ids(ids[s] for s in lane.successors if s in ids))
        for neighbor, target in ((lane.left_neighbor, record.adjacent_lane_change_left),
                                 (lane.right_neighbor, record.adjacent_lane_change_right)):
            if neighbor is not None and neighbor in ids:
                target.id = ids[neighbor]
        access = {"BUS": "ONLY_BUS", "BIKE": "ONLY_BIKE"}.get(lane.lane_type, "NO_RESTRICTION")
        record.access_restriction.type = rn.ACCESS_TYPES.index(access)
        if lane.is_intersection and junction_id:
            record.parent_segment_or_junction.id = junction_id
            record.turn_type_in_parent_junction = rn.TURN_TYPES.index(_TURNS.get(lane.turn_direction, "UNKNOWN"))
        if light is not None:
            record.traffic_controls.extend(_global_ids(light))

    def _add_light(self, light: list[bytes]) -> None:
        """The traffic light element and its three faces."""
        element = self.fragment.elements.add()
        element.id.id = light[0]
        element.element.traffic_control_element.traffic_light.face_states.extend(_global_ids(light[1:]))
        for face_id, color in zip(light[1:], FACE_COLORS):
            element = self.fragment.elements.add()
            element.id.id = face_id
            getattr(element.element.traffic_control_element, f"signal_{color}_face").SetInParent()


def _global_ids(values) -> list:
    out = []
    for value in values:
        gid = rn.MapElement().id
        gid.id = value
        out.append(gid)
    return out
