"""An INTERACTION map (lanelet2 OSM) read with lanelet2 itself, once per file and process, into the schema's map
polylines and typed links in world coordinates (`MapTemplate`); each case then only subtracts its origin.

The file is loaded as the dataset's own tools load it: `lanelet2.io.load` with a `UtmProjector` at origin (0, 0),
which turns the nodes' lat/lon into the metres the track files use. What is kept (SCHEMA.md section 8):
- every lanelet that is not a crosswalk, in id order: lanelet2's own centreline (LANE_CENTERLINE, `lane_type` from
  the subtype, `turn_direction` where tagged, `has_traffic_control`, `speed_limit_mps` where a speed_limit tag or
  element gives one) and its left and right bounds as lanelet2 orients them for the lanelet (LANE_BOUNDARY with
  the mark from the line's type/subtype/color, or ROAD_EDGE where the bound is a kerb, border or wall), linked by
  LEFT_BOUNDARY / RIGHT_BOUNDARY;
- lane links from lanelet2's routing graphs under its traffic rules (Germany: the rules lanelet2 ships) for
  vehicles, buses and bicycles (`lane_links`): following -> SUCCESSOR, previous -> PREDECESSOR, the lane to the
  left / right (whether or not a lane change is allowed across the line) -> LEFT_NEIGHBOR / RIGHT_NEIGHBOR;
- crosswalk lanelets as closed outlines (CROSSWALK: left bound, then the right bound backwards);
- line strings no lanelet uses: kerbs and walls as ROAD_EDGE, painted lines as ROAD_LINE, stop signs (traffic_sign
  usR1-1 / de206) as STOP_SIGN points with CONTROLS links to the lanes that yield to them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import lanelet2
import numpy as np
from lanelet2.io import Origin
from lanelet2.projection import UtmProjector
from smartpretrain.convert.bounds import check_map_points
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.errors import SkipScenario
from smartpretrain.convert.geometry import resample_polylines
from smartpretrain.convert.interaction.tags import CROSSWALK_SUBTYPE, UnknownTag, lane_type, line_kind, standalone_kind
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.schema import EdgeType, MarkType, PolylineType, RoadEdgeType, TurnDirection

_CONTROLLING = frozenset({"right_of_way", "all_way_stop"})  # elements whose `yield` lanelets are controlled
_SIGNALS = frozenset({"traffic_light", "traffic_sign"})  # elements that control the lanelets owning them
_SPEED = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(mph|km/h|kmh|kph)?\s*$", re.IGNORECASE)
_MPS = {"mph": 0.44704, "km/h": 1 / 3.6, "kmh": 1 / 3.6, "kph": 1 / 3.6}
_TURNS = {"left": TurnDirection.LEFT, "right": TurnDirection.RIGHT, "straight": TurnDirection.NONE}


def projector() -> UtmProjector:
    """The dataset's projection: UTM at origin (0, 0) (its maps' nodes are lat/lon around that origin)."""
    return UtmProjector(Origin(0.0, 0.0))


# Lane links come from the routing graphs of these road users: lanelet2 leaves a bus or bicycle lane out of the
# plain vehicle's graph, so a map holding such lanelets is also routed for buses / bicycles (the union links every
# lane a vehicle or a bicycle may use); a graph costs ~0.1 s, so only the ones the map needs are built.
ROUTING_PARTICIPANTS = {"Vehicle": None, "VehicleBus": {"bus_lane"}, "Bicycle": {"bicycle_lane", "shared_walkway"}}


def traffic_rules(participant: str = "Vehicle"):
    """lanelet2's traffic rules for one road user (Germany: the only rules lanelet2 ships)."""
    return lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany,
                                         getattr(lanelet2.traffic_rules.Participants, participant))


@dataclass(frozen=True)
class MapTemplate:
    """A map's polylines (world metres, concatenated) with their attributes and links, before any origin.

    Every case of a location has the same map, so it is resampled once per spacing (in float64 world metres) and a
    case only checks the coordinate bound around its origin and subtracts it: the arrays MapBuilder would give
    for the same polylines and links (a test compares the two), at a fraction of the cost.
    """

    points: np.ndarray  # [P, 3]
    counts: np.ndarray  # [M]
    polyline_type: np.ndarray
    source_id: np.ndarray
    lane_type: np.ndarray
    mark_type: np.ndarray
    road_edge_type: np.ndarray
    turn_direction: np.ndarray
    has_traffic_control: np.ndarray
    speed_limit_mps: np.ndarray
    edges: np.ndarray  # [E, 3]: src, dst, EdgeType
    num_lanes: int
    _resampled: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)

    def builder(self) -> MapBuilder:
        """The map as a MapBuilder (the generic path; `build` gives its result faster)."""
        builder = MapBuilder()
        builder.extend(self.points, self.counts, self.polyline_type, self.source_id, lane_type=self.lane_type,
                       mark_type=self.mark_type, road_edge_type=self.road_edge_type,
                       turn_direction=self.turn_direction, has_traffic_control=self.has_traffic_control,
                       speed_limit_mps=self.speed_limit_mps)
        builder.link_typed(self.edges[:, 0], self.edges[:, 2], self.edges[:, 1])
        return builder

    def build(self, origin: np.ndarray, config: ConvertConfig) -> dict[str, np.ndarray]:
        """The schema map arrays of this map around `origin`, resampled at the config's spacing."""
        offsets = self.offsets
        check_map_points(self.points, offsets, self.source_id, origin)
        key = (config.map_spacing_m, config.map_tolerance_m)
        if key not in self._resampled:
            self._resampled[key] = resample_polylines(self.points, offsets, *key)
        points, new_offsets = self._resampled[key]
        edges = self.edges.reshape(-1, 3)
        return {"map_points": (points - origin).astype(np.float32), "polyline_offsets": new_offsets.astype(np.int32),
                "polyline_type": self.polyline_type, "polyline_source_id": self.source_id,
                "lane_type": self.lane_type, "mark_type": self.mark_type, "road_edge_type": self.road_edge_type,
                "is_intersection": np.zeros(len(self.counts), dtype=bool), "turn_direction": self.turn_direction,
                "has_traffic_control": self.has_traffic_control, "speed_limit_mps": self.speed_limit_mps,
                "edge_index": edges[:, :2].astype(np.int32), "edge_type": edges[:, 2].astype(np.uint8),
                "external_edge_src": np.zeros(0, dtype=np.int32), "external_edge_type": np.zeros(0, dtype=np.uint8),
                "external_edge_target_id": np.zeros(0, dtype=np.int64)}


class _Polylines:
    """The template being collected: one entry per polyline, in reading order."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.rows: list[tuple[int, int, int, int, int, int, bool, float]] = []
        self.edges: list[tuple[int, int, int]] = []

    def add(self, points: np.ndarray, kind: PolylineType, source_id: int, *, lane: int = 0, mark: int = 0,
            turn: int = 0, control: bool = False, speed: float = math.nan) -> int:
        edge_type = RoadEdgeType.BOUNDARY if kind == PolylineType.ROAD_EDGE else RoadEdgeType.UNKNOWN
        self.points.append(points)
        self.rows.append((int(kind), int(source_id), lane, mark, int(edge_type), turn, control, speed))
        return len(self.rows) - 1

    def template(self, num_lanes: int) -> MapTemplate:
        columns = list(zip(*self.rows)) if self.rows else [()] * 8
        dtypes = (np.uint8, np.int64, np.uint8, np.uint8, np.uint8, np.uint8, bool, np.float32)
        kind, sid, lane, mark, edge, turn, control, speed = (np.array(c, dtype=d) for c, d in zip(columns, dtypes))
        points = np.concatenate(self.points) if self.points else np.zeros((0, 3))
        edges = np.array(self.edges, dtype=np.int64).reshape(-1, 3)
        return MapTemplate(points, np.array([len(p) for p in self.points], dtype=np.int64), kind, sid, lane, mark,
                           edge, turn, control, speed, edges, num_lanes)


def _xyz(line) -> np.ndarray:
    return np.array([(p.x, p.y, p.z) for p in line], dtype=np.float64).reshape(-1, 3)


def _speed_limit_mps(text: str | None) -> float:
    """A speed limit tag or sign type ("40mph", "50 km/h", "50": km/h as lanelet2 infers) in m/s; NaN if none."""
    match = _SPEED.match(text or "")
    if not match:
        return math.nan
    unit = (match.group(2) or "km/h").lower()
    return float(match.group(1)) * _MPS[unit]


def _regulation(lanelet_map) -> tuple[set[int], dict[int, float], dict[int, list]]:
    """(ids of lanelets under a traffic control, speed limit per lanelet id, stop-sign line strings per controlled
    lanelet id) from the regulatory elements."""
    controlled: set[int] = set()
    speeds: dict[int, float] = {}
    signs: dict[int, list] = {}
    for lanelet in lanelet_map.laneletLayer:
        for element in lanelet.regulatoryElements:
            attributes = dict(element.attributes)
            subtype = attributes.get("subtype")
            if subtype == "speed_limit":
                speeds.setdefault(lanelet.id, _speed_limit_mps(attributes.get("sign_type")))
            parameters = dict(element.parameters)
            targets = [x.id for x in parameters.get("yield", [])] if subtype in _CONTROLLING else \
                [lanelet.id] if subtype in _SIGNALS else []
            stop_signs = [x for x in parameters.get("refers", [])
                          if standalone_kind(dict(getattr(x, "attributes", {}))) == PolylineType.STOP_SIGN]
            for target in targets:
                controlled.add(target)
                signs.setdefault(target, []).extend(stop_signs)
    return controlled, speeds, signs


def _lanes(lanelet_map, controlled: set[int], speeds: dict[int, float], found: _Polylines
           ) -> tuple[dict[int, int], list, set[int]]:
    """Centreline + both bounds of every non-crosswalk lanelet; (centreline index per lanelet id, the crosswalk
    lanelets, ids of every line string used as a bound)."""
    centerline_of: dict[int, int] = {}
    crosswalks = []
    bound_ids: set[int] = set()
    for lanelet in sorted(lanelet_map.laneletLayer, key=lambda x: x.id):
        attributes = dict(lanelet.attributes)
        bound_ids.update((lanelet.leftBound.id, lanelet.rightBound.id))
        if attributes.get("subtype") == CROSSWALK_SUBTYPE:
            crosswalks.append(lanelet)
            continue
        kind = lane_type(attributes.get("subtype"), lanelet.id)
        speed = _speed_limit_mps(attributes["speed_limit"]) if "speed_limit" in attributes else \
            speeds.get(lanelet.id, math.nan)
        turn = _TURNS.get(attributes.get("turn_direction", ""), TurnDirection.NONE)
        center = found.add(_xyz(lanelet.centerline), PolylineType.LANE_CENTERLINE, lanelet.id, lane=int(kind),
                           turn=int(turn), control=lanelet.id in controlled, speed=speed)
        centerline_of[lanelet.id] = center
        for bound, relation in ((lanelet.leftBound, EdgeType.LEFT_BOUNDARY),
                                (lanelet.rightBound, EdgeType.RIGHT_BOUNDARY)):
            line = line_kind(dict(bound.attributes), bound.id, as_bound=True, inverted=bound.inverted())
            index = found.add(_xyz(bound), line.polyline_type, lanelet.id, mark=int(line.mark_type))
            found.edges.append((center, index, int(relation)))
    return centerline_of, crosswalks, bound_ids


def lane_links(lanelet_map) -> dict[int, set[tuple[int, int]]]:
    """Lanelet id -> {(EdgeType, target lanelet id)} from lanelet2's routing graphs (`ROUTING_PARTICIPANTS`):
    following -> SUCCESSOR, previous -> PREDECESSOR, the lane beside on the left / right, whether or not the line
    between may be crossed (`left` or `adjacentLeft`) -> LEFT_NEIGHBOR / RIGHT_NEIGHBOR."""
    links: dict[int, set[tuple[int, int]]] = {}
    subtypes = {dict(lanelet.attributes).get("subtype") for lanelet in lanelet_map.laneletLayer}
    for participant, needed_for in ROUTING_PARTICIPANTS.items():
        if needed_for is not None and not subtypes & needed_for:
            continue
        graph = lanelet2.routing.RoutingGraph(lanelet_map, traffic_rules(participant))
        for lanelet in lanelet_map.laneletLayer:
            found = links.setdefault(lanelet.id, set())
            found.update((int(EdgeType.SUCCESSOR), t.id) for t in graph.following(lanelet))
            found.update((int(EdgeType.PREDECESSOR), t.id) for t in graph.previous(lanelet))
            for relation, changeable, fixed in ((EdgeType.LEFT_NEIGHBOR, graph.left, graph.adjacentLeft),
                                                (EdgeType.RIGHT_NEIGHBOR, graph.right, graph.adjacentRight)):
                neighbour = changeable(lanelet) or fixed(lanelet)
                if neighbour is not None:
                    found.add((int(relation), neighbour.id))
    return links


def _lane_links(lanelet_map, centerline_of: dict[int, int], found: _Polylines) -> None:
    """Typed links between centrelines, in lanelet-id order, then relation and target order."""
    links = lane_links(lanelet_map)
    for lanelet_id in sorted(centerline_of):
        for relation, target in sorted(links.get(lanelet_id, ())):
            if target in centerline_of:
                found.edges.append((centerline_of[lanelet_id], centerline_of[target], relation))


def _crosswalks(crosswalks: list, found: _Polylines) -> None:
    for lanelet in crosswalks:
        left, right = _xyz(lanelet.leftBound), _xyz(lanelet.rightBound)
        found.add(np.concatenate([left, right[::-1], left[:1]]), PolylineType.CROSSWALK, lanelet.id)


def _standalone(lanelet_map, bound_ids: set[int], centerline_of: dict[int, int], signs_of: dict[int, list],
                found: _Polylines) -> None:
    """Kerbs, painted lines and stop signs no lanelet uses; each stop sign controls the lanes that yield to it."""
    area_bounds = {line.id for area in lanelet_map.areaLayer for line in area.outerBound}
    sign_index: dict[int, int] = {}
    for line in sorted(lanelet_map.lineStringLayer, key=lambda x: x.id):
        if line.id in bound_ids or line.id in area_bounds:
            continue
        attributes = dict(line.attributes)
        kind = standalone_kind(attributes)
        if kind is None or len(line) == 0:
            continue
        points = _xyz(line)
        if kind == PolylineType.STOP_SIGN:
            sign_index[line.id] = found.add(points.mean(axis=0, keepdims=True), kind, line.id)
        else:
            mark = line_kind(attributes, line.id, as_bound=False).mark_type if kind == PolylineType.ROAD_LINE \
                else MarkType.NONE
            found.add(points, kind, line.id, mark=int(mark))
    for lanelet_id in sorted(signs_of):
        lane = centerline_of.get(lanelet_id)
        candidates = [s for s in signs_of[lanelet_id] if s.id in sign_index]
        if lane is None or not candidates:
            continue
        end = found.points[lane][-1, :2]
        nearest = min(candidates, key=lambda s: (float(np.hypot(*(_xyz(s).mean(axis=0)[:2] - end))), s.id))
        found.edges.append((sign_index[nearest.id], lane, int(EdgeType.CONTROLS)))


def parse_map(path: Path) -> MapTemplate:
    """Load one OSM map with lanelet2 and collect its polylines (module doc); raises SkipScenario for a map that
    lanelet2 cannot load or that holds a tag outside lanelet2's specification."""
    try:
        lanelet_map = lanelet2.io.load(str(path), projector())
    except Exception as exc:  # lanelet2 raises its own ParseError / RuntimeError kinds
        raise SkipScenario("malformed map", f"{path}: {type(exc).__name__}: {exc}") from exc
    found = _Polylines()
    try:
        controlled, speeds, signs_of = _regulation(lanelet_map)
        centerline_of, crosswalks, bound_ids = _lanes(lanelet_map, controlled, speeds, found)
        _lane_links(lanelet_map, centerline_of, found)
        _crosswalks(crosswalks, found)
        _standalone(lanelet_map, bound_ids, centerline_of, signs_of, found)
    except UnknownTag as exc:
        raise SkipScenario(exc.reason, f"{path}: {exc.detail}") from exc
    bad = [i for i, p in enumerate(found.points) if not np.isfinite(p).all()]
    if bad:
        raise SkipScenario("malformed map", f"{path}: polyline of source id {found.rows[bad[0]][1]} has non-finite "
                           f"coordinates")
    return found.template(num_lanes=len(centerline_of))


_CACHE: dict[tuple[str, int, int], MapTemplate | SkipScenario] = {}


def load_map(path: Path) -> MapTemplate:
    """The parsed map at `path`, parsed once per process (a file rewritten in place is parsed again); a missing or
    unusable map raises SkipScenario every time it is asked for."""
    try:
        stat = path.stat()
    except OSError as exc:
        raise SkipScenario("missing map", f"{path}: {exc.strerror or exc}") from exc
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    cached = _CACHE.get(key)
    if cached is None:
        try:
            cached = parse_map(path)
        except SkipScenario as exc:
            cached = exc
        if len(_CACHE) >= 8:  # a run reads one location after another: keep the last few
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = cached
    if isinstance(cached, SkipScenario):
        raise SkipScenario(cached.reason, cached.detail)
    return cached
