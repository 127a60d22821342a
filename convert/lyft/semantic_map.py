"""One Lyft semantic map (`semantic_map.pb`, a `MapFragment`) parsed into world-frame arrays, once per process.

What is read (road_network.proto): every `Lane` element's left and right boundary (centimetre deltas in its
GeoFrame, geo.py), `lanes_ahead` (successors), `adjacent_lane_change_left/right` (neighbours; an empty id means
none), `traffic_controls`, `access_restriction`, `turn_type_in_parent_junction` and `parent_segment_or_junction`;
`RoadNetworkSegment` speed limits; `Junction` members; `TrafficControlElement` crosswalks (polygons), traffic
lights and light faces. Derived here once for the whole map: the lane centreline (`centerline`), predecessors (the
inverse of every lane's lanes_ahead) and the bounding boxes and grid the per-scenario crop uses.

Element ids are bytes (`GlobalId.id`); as schema source ids they become int64 keys (`element_key`): ids of up to
7 bytes as their big-endian integer (invertible, below 2^56), longer ones a 62-bit hash with bit 62 set, so the two
kinds never collide.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from google.protobuf.message import DecodeError
from smartpretrain.convert.lane_grid import LaneGrid
from smartpretrain.convert.lyft import road_network as rn
from smartpretrain.convert.lyft.centerline import midline
from smartpretrain.convert.lyft.geo import deltas_to_world, frame_to_world
from smartpretrain.convert.lyft.outline import convex_outline
from smartpretrain.schema import EdgeType, LaneType, MarkType, SignalState, TurnDirection


class MapFormatError(ValueError):
    """A semantic map that cannot be read (not a MapFragment, or an element whose geometry is unusable)."""


def element_key(element_id: bytes) -> int:
    """The int64 source id of a map element id (module doc)."""
    if len(element_id) <= 7:
        return int.from_bytes(element_id, "big")
    digest = int.from_bytes(hashlib.blake2b(element_id, digest_size=8).digest(), "big")
    return (digest & ((1 << 62) - 1)) | (1 << 62)


_ACCESS_LANE_TYPE = {"NO_RESTRICTION": LaneType.VEHICLE, "ONLY_HOV": LaneType.VEHICLE,
                     "ONLY_TURN": LaneType.VEHICLE, "ONLY_BUS": LaneType.BUS, "ONLY_BIKE": LaneType.BIKE}
_TURN = {"LEFT": TurnDirection.LEFT, "SHARP_LEFT": TurnDirection.LEFT, "U_TURN": TurnDirection.LEFT,
         "RIGHT": TurnDirection.RIGHT, "SHARP_RIGHT": TurnDirection.RIGHT}
# Lyft divider -> MarkType as seen from the lane; two-line dividers depend on the side (far/near the lane).
_PLAIN_MARK = {"UNKNOWN": MarkType.UNKNOWN, "NONE": MarkType.NONE, "SINGLE_YELLOW_SOLID": MarkType.SOLID_YELLOW,
               "SINGLE_WHITE_SOLID": MarkType.SOLID_WHITE, "SINGLE_YELLOW_DASHED": MarkType.DASHED_YELLOW,
               "SINGLE_WHITE_DASHED": MarkType.DASHED_WHITE, "DOUBLE_YELLOW_SOLID": MarkType.DOUBLE_SOLID_YELLOW,
               "DOUBLE_WHITE_SOLID": MarkType.DOUBLE_SOLID_WHITE, "CURB_RED": MarkType.NONE,
               "CURB_YELLOW": MarkType.NONE, "CURB": MarkType.NONE}
_SIDED_MARK = {  # divider -> (as a left boundary: far line on the left; as a right boundary: far line on the right)
    "DOUBLE_YELLOW_SOLID_FAR_DASHED_NEAR": (MarkType.SOLID_DASH_YELLOW, MarkType.DASH_SOLID_YELLOW),
    "DOUBLE_YELLOW_DASHED_FAR_SOLID_NEAR": (MarkType.DASH_SOLID_YELLOW, MarkType.SOLID_DASH_YELLOW),
}


def _face_state(name: str) -> SignalState:
    """SignalState of a light face field name (road_network.proto's signal_*): arrows and u-turns are ARROW_*."""
    if name.startswith("signal_flashing"):
        return SignalState.FLASHING_CAUTION if name.endswith("yellow") else SignalState.FLASHING_STOP
    color = next(c for c in ("red", "yellow", "green") if f"_{c}" in name)
    arrow = "arrow" in name or "u_turn" in name
    return {("red", False): SignalState.STOP, ("yellow", False): SignalState.CAUTION,
            ("green", False): SignalState.GO, ("red", True): SignalState.ARROW_STOP,
            ("yellow", True): SignalState.ARROW_CAUTION, ("green", True): SignalState.ARROW_GO}[(color, arrow)]


FACE_STATES: dict[str, SignalState] = {name: _face_state(name) for name in rn.FACE_FIELDS.values()}


@dataclass
class LyftMap:
    """Every lane (boundaries, centreline, attributes, links), crosswalk and junction of one map, world frame."""

    path: Path
    lane_ids: list[bytes]
    lane_keys: np.ndarray  # int64 [L]
    left: list[np.ndarray]  # [n,3] world
    right: list[np.ndarray]
    center: list[np.ndarray]
    lane_type: np.ndarray  # uint8 [L]
    left_mark: np.ndarray  # uint8 [L]
    right_mark: np.ndarray
    is_intersection: np.ndarray  # bool [L]
    turn_direction: np.ndarray  # uint8 [L]
    has_traffic_control: np.ndarray  # bool [L]
    speed_limit: np.ndarray  # float32 [L], NaN when not given
    links: list[list[tuple[int, bytes]]]  # per lane: (EdgeType, target id)
    lane_faces: list[tuple[str, ...]]  # per lane: the light-face ids among its traffic controls
    lane_has_light: np.ndarray  # bool [L]: a traffic light or face among its traffic controls
    face_state: dict[str, SignalState]  # light-face id -> the state it shows when active
    crosswalk_keys: np.ndarray  # int64 [C]
    crosswalks: list[np.ndarray]  # closed outlines [n,3]
    junction_keys: np.ndarray  # int64 [J]
    junction_lanes: list[np.ndarray]  # lane indices of each junction
    junction_outlines: list[np.ndarray]  # closed convex outline of each junction's lane boundaries
    lane_bbox: np.ndarray  # [L,4]
    crosswalk_bbox: np.ndarray  # [C,4]
    grid: LaneGrid = field(repr=False)
    skipped_elements: int = 0  # lanes / crosswalks without usable geometry, left out

    @property
    def lane_index(self) -> dict[bytes, int]:
        """Lane id -> its index (built on first use)."""
        index = self.__dict__.get("_lane_index")
        if index is None:
            index = self.__dict__["_lane_index"] = {lane_id: i for i, lane_id in enumerate(self.lane_ids)}
        return index

    @property
    def num_lanes(self) -> int:
        return len(self.lane_ids)

    @property
    def placed(self) -> bool:
        return bool(self.num_lanes or len(self.crosswalks))


def _frame_matrix(frame, ecef_to_world: np.ndarray) -> np.ndarray:
    origin = frame.origin
    altitude = origin.altitude_cm if origin.HasField("altitude_cm") else 0
    return frame_to_world(origin.lat_e7, origin.lng_e7, frame.bearing_degrees, altitude, ecef_to_world)


def _boundary(boundary, matrix: np.ndarray) -> np.ndarray:
    return deltas_to_world(boundary.vertex_deltas_x_cm, boundary.vertex_deltas_y_cm, boundary.vertex_deltas_z_cm,
                           matrix)


def _mark(boundary, points: np.ndarray, side: int) -> MarkType:
    """The divider type covering the longest stretch of the boundary (type_change_point_cm: where it changes)."""
    types = list(boundary.divider_type)
    if not types:
        return MarkType.NONE
    if len(types) > 1 and len(boundary.type_change_point_cm) == len(types) - 1:
        total = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))) * 100.0
        cuts = np.clip(np.concatenate([[0.0], np.asarray(boundary.type_change_point_cm, float), [total]]), 0, total)
        chosen = types[int(np.argmax(np.diff(cuts)))]
    else:
        chosen = types[0]
    name = rn.DIVIDER_TYPES[chosen] if 0 <= chosen < len(rn.DIVIDER_TYPES) else "UNKNOWN"
    return _SIDED_MARK[name][side] if name in _SIDED_MARK else _PLAIN_MARK[name]


def _bbox(parts: list[np.ndarray]) -> np.ndarray:
    xy = np.concatenate(parts)[:, :2]
    return np.concatenate([xy.min(axis=0), xy.max(axis=0)])


def parse_map(path: Path, data: bytes, world_to_ecef: np.ndarray | None) -> LyftMap:
    """Parse the map bytes; `world_to_ecef` may be None only for a map without placed elements."""
    try:
        fragment = rn.MapFragment.FromString(data)
    except DecodeError as exc:
        raise MapFormatError(f"{path}: not a Lyft MapFragment ({exc})") from exc
    by_kind: dict[str, list] = {"lane": [], "segment": [], "junction": [], "traffic_control_element": []}
    for element in fragment.elements:
        kind = element.element.WhichOneof("element")
        if kind in by_kind:
            by_kind[kind].append(element)
    needs_frame = by_kind["lane"] or by_kind["traffic_control_element"]
    if needs_frame and world_to_ecef is None:
        raise MapFormatError(f"{path}: the map has elements but no meta.json gives world_to_ecef (--meta)")
    ecef_to_world = np.linalg.inv(world_to_ecef) if world_to_ecef is not None else np.eye(4)
    return _MapParts(path, by_kind, ecef_to_world).build()


class _MapParts:
    """The parse, element kind by element kind (one method each), then the derived arrays."""

    def __init__(self, path: Path, by_kind: dict[str, list], ecef_to_world: np.ndarray) -> None:
        self.path, self.by_kind, self.ecef_to_world = path, by_kind, ecef_to_world
        self.skipped = 0

    def _junctions(self) -> tuple[dict[bytes, bool], dict[bytes, list[bytes]]]:
        nontrivial, members = {}, {}
        for element in self.by_kind["junction"]:
            junction = element.element.junction
            nontrivial[element.id.id] = bool(junction.is_non_trivial_intersection)
            members[element.id.id] = [lane.id for lane in junction.lanes]
        return nontrivial, members

    def _controls(self) -> tuple[dict[str, SignalState], set[bytes], list[tuple[int, np.ndarray]]]:
        faces, lights, crosswalks = {}, set(), []
        for element in self.by_kind["traffic_control_element"]:
            tce = element.element.traffic_control_element
            kind = tce.WhichOneof("Type")
            if kind in FACE_STATES:
                faces[element.id.id.decode("utf-8", "replace")] = FACE_STATES[kind]
            elif kind == "traffic_light":
                lights.add(element.id.id)
            elif kind == "pedestrian_crosswalk" and len(tce.points_x_deltas_cm):
                try:
                    outline = deltas_to_world(tce.points_x_deltas_cm, tce.points_y_deltas_cm,
                                              tce.points_z_deltas_cm, _frame_matrix(tce.geo_frame,
                                                                                   self.ecef_to_world))
                except ValueError:
                    self.skipped += 1
                    continue
                crosswalks.append((element_key(element.id.id), np.concatenate([outline, outline[:1]])))
        return faces, lights, crosswalks

    def _speed_limits(self) -> dict[bytes, tuple[float, float]]:
        limits = {}
        for element in self.by_kind["segment"]:
            segment = element.element.segment
            forward = float(segment.speed_limit_meters_per_second)
            backward = float(segment.backward_direction_speed_limit_meters_per_second) or forward
            limits[element.id.id] = (forward, backward)
        return limits

    def build(self) -> LyftMap:
        nontrivial, members = self._junctions()
        in_junction = {lane for junction, lanes in members.items() if nontrivial[junction] for lane in lanes}
        faces, lights, crosswalks = self._controls()
        limits = self._speed_limits()
        lanes = _LaneRows()
        for element in self.by_kind["lane"]:
            lane = element.element.lane
            matrix = _frame_matrix(lane.geo_frame, self.ecef_to_world)
            try:
                left, right = _boundary(lane.left_boundary, matrix), _boundary(lane.right_boundary, matrix)
            except ValueError:
                self.skipped += 1
                continue
            if not len(left) or not len(right) or not (np.isfinite(left).all() and np.isfinite(right).all()):
                self.skipped += 1
                continue
            parent = lane.parent_segment_or_junction.id
            controls = [c.id for c in lane.traffic_controls]
            forward, backward = limits.get(parent, (0.0, 0.0))
            limit = backward if lane.orientation_in_parent_segment == rn.ORIENTATION_BACKWARD else forward
            access = rn.ACCESS_TYPES[lane.access_restriction.type] \
                if 0 <= lane.access_restriction.type < len(rn.ACCESS_TYPES) else "UNKNOWN"
            turn = rn.TURN_TYPES[lane.turn_type_in_parent_junction] \
                if 0 <= lane.turn_type_in_parent_junction < len(rn.TURN_TYPES) else "UNKNOWN"
            links = [(EdgeType.SUCCESSOR, ahead.id) for ahead in lane.lanes_ahead]
            links += [(relation, neighbor.id) for relation, neighbor in
                      ((EdgeType.LEFT_NEIGHBOR, lane.adjacent_lane_change_left),
                       (EdgeType.RIGHT_NEIGHBOR, lane.adjacent_lane_change_right)) if neighbor.id]
            lane_faces = tuple(c.decode("utf-8", "replace") for c in controls
                               if c.decode("utf-8", "replace") in faces)
            lanes.add(element.id.id, parent, left, right, links, lane_faces, {
                "lane_type": _ACCESS_LANE_TYPE.get(access, LaneType.NONE),
                "left_mark": _mark(lane.left_boundary, left, 0), "right_mark": _mark(lane.right_boundary, right, 1),
                "is_intersection": element.id.id in in_junction or nontrivial.get(parent, False),
                "turn_direction": _TURN.get(turn, TurnDirection.NONE), "has_traffic_control": bool(controls),
                "speed_limit": limit if limit > 0 else np.nan,
                "lane_has_light": bool(lane_faces) or any(c in lights for c in controls)})
        return lanes.finish(self.path, faces, crosswalks, members, self.skipped)


class _LaneRows:
    """Lanes as they are parsed, then the per-map arrays, predecessors and the crop grid."""

    def __init__(self) -> None:
        self.ids: list[bytes] = []
        self.left: list[np.ndarray] = []
        self.right: list[np.ndarray] = []
        self.links: list[list[tuple[int, bytes]]] = []
        self.faces: list[tuple[str, ...]] = []
        self.parents: list[bytes] = []
        self.attrs: dict[str, list] = {}

    def add(self, lane_id: bytes, parent: bytes, left: np.ndarray, right: np.ndarray, links: list, faces: tuple,
            attrs: dict) -> None:
        self.ids.append(lane_id)
        self.parents.append(parent)
        self.left.append(left)
        self.right.append(right)
        self.links.append(links)
        self.faces.append(faces)
        for name, value in attrs.items():
            self.attrs.setdefault(name, []).append(value)

    def finish(self, path: Path, faces: dict[str, SignalState], crosswalks: list, members: dict, skipped: int
               ) -> LyftMap:
        index = {lane_id: i for i, lane_id in enumerate(self.ids)}
        for i, links in enumerate(self.links):  # predecessors: the inverse of every lane's lanes_ahead
            for relation, target in list(links):
                if relation == EdgeType.SUCCESSOR and target in index:
                    self.links[index[target]].append((EdgeType.PREDECESSOR, self.ids[i]))
        lane_bbox = np.array([_bbox([lb, rb]) for lb, rb in zip(self.left, self.right)]).reshape(-1, 4)
        crosswalk_bbox = np.array([_bbox([c]) for _, c in crosswalks]).reshape(-1, 4)
        attr = {name: np.asarray(self.attrs.get(name, []), dtype=dtype) for name, dtype in (
            ("lane_type", np.uint8), ("left_mark", np.uint8), ("right_mark", np.uint8), ("is_intersection", bool),
            ("turn_direction", np.uint8), ("has_traffic_control", bool), ("speed_limit", np.float32),
            ("lane_has_light", bool))}
        children: dict[bytes, set[int]] = {}
        for i, parent in enumerate(self.parents):
            children.setdefault(parent, set()).add(i)
        junction_lanes = [np.array(sorted({index[m] for m in lanes if m in index} | children.get(junction, set())),
                                   dtype=np.int64) for junction, lanes in members.items()]
        return LyftMap(
            path=path, lane_ids=self.ids, lane_keys=np.array([element_key(i) for i in self.ids], dtype=np.int64),
            left=self.left, right=self.right, center=[midline(lb, rb) for lb, rb in zip(self.left, self.right)],
            links=self.links, lane_faces=self.faces, face_state=faces,
            crosswalk_keys=np.array([k for k, _ in crosswalks], dtype=np.int64),
            crosswalks=[c for _, c in crosswalks],
            junction_keys=np.array([element_key(j) for j in members], dtype=np.int64), junction_lanes=junction_lanes,
            junction_outlines=[convex_outline(np.concatenate([p for m in lanes.tolist()
                                                              for p in (self.left[m], self.right[m])]))
                               if len(lanes) else np.zeros((0, 3)) for lanes in junction_lanes],
            lane_bbox=lane_bbox, crosswalk_bbox=crosswalk_bbox,
            grid=LaneGrid.build(lane_bbox), skipped_elements=skipped, **attr)
