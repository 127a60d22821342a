"""What lanelet2's tags mean in schema terms: lanelet subtypes -> lane types, line-string types -> polyline kinds
and painted marks.

The vocabulary is lanelet2's own tagging specification (lanelet2_core/doc/LaneletAndAreaTagging.md and
LinestringTagging.md), which the INTERACTION maps follow. A tag outside it is refused by name (`UnknownTag`), so a
map in another dialect is reported instead of being converted into wrong lane types or marks.
"""

from __future__ import annotations

from dataclasses import dataclass

from smartpretrain.schema import LaneType, MarkType, PolylineType

# Lanelet subtypes (the spec: "if the subtype tag is not set, road is assumed" in its tables' sense).
CROSSWALK_SUBTYPE = "crosswalk"
LANE_TYPES: dict[str, LaneType] = {
    "road": LaneType.VEHICLE,
    "highway": LaneType.FREEWAY,
    "play_street": LaneType.VEHICLE,
    "emergency_lane": LaneType.VEHICLE,
    "exit": LaneType.VEHICLE,
    "bus_lane": LaneType.BUS,
    "bicycle_lane": LaneType.BIKE,
    # Ways for pedestrians: lanes of no vehicle type (LaneType NONE: "the source does not say" a vehicle type).
    "walkway": LaneType.NONE,
    "shared_walkway": LaneType.NONE,
    "stairs": LaneType.NONE,
}
DEFAULT_LANELET_SUBTYPE = "road"

# Line-string types that can bound a lanelet (LinestringTagging.md).
PAINTED = frozenset({"line_thin", "line_thick"})
PHYSICAL = frozenset({"curbstone", "road_border", "guard_rail", "wall", "fence", "jersey_barrier"})
UNPAINTED = frozenset({"virtual"})
OTHER_BOUNDS = frozenset({"zebra_marking", "pedestrian_marking", "bike_marking", "keepout", "gate", "door", "rail"})
BOUND_TYPES = PAINTED | PHYSICAL | UNPAINTED | OTHER_BOUNDS
# Line strings that are never lane boundaries: signs, lights, symbols; not kept unless named below.
STOP_SIGN_SUBTYPES = frozenset({"usR1-1", "de206"})  # the US (MUTCD R1-1) and German (VZ 206) stop signs

_MARKS: dict[tuple[str, str], MarkType] = {
    ("solid", "white"): MarkType.SOLID_WHITE,
    ("solid", "yellow"): MarkType.SOLID_YELLOW,
    ("solid", "blue"): MarkType.SOLID_BLUE,
    ("dashed", "white"): MarkType.DASHED_WHITE,
    ("dashed", "yellow"): MarkType.DASHED_YELLOW,
    ("solid_solid", "white"): MarkType.DOUBLE_SOLID_WHITE,
    ("solid_solid", "yellow"): MarkType.DOUBLE_SOLID_YELLOW,
    ("dashed_dashed", "white"): MarkType.DOUBLE_DASH_WHITE,
    ("dashed_dashed", "yellow"): MarkType.DOUBLE_DASH_YELLOW,
    ("dashed_solid", "white"): MarkType.DASH_SOLID_WHITE,
    ("dashed_solid", "yellow"): MarkType.DASH_SOLID_YELLOW,
    ("solid_dashed", "white"): MarkType.SOLID_DASH_WHITE,
    ("solid_dashed", "yellow"): MarkType.SOLID_DASH_YELLOW,
}
_MIRRORED = {"dashed_solid": "solid_dashed", "solid_dashed": "dashed_solid"}


class UnknownTag(ValueError):
    """A lanelet or line-string tag outside lanelet2's specification: `reason` names which kind."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


def lane_type(subtype: str | None, lanelet_id: int) -> LaneType:
    """The LaneType of a (non-crosswalk) lanelet subtype; an untagged lanelet is a road."""
    name = DEFAULT_LANELET_SUBTYPE if subtype is None else subtype
    if name not in LANE_TYPES:
        raise UnknownTag("unknown lanelet subtype", f"lanelet {lanelet_id} has subtype={name!r} (known: "
                         f"{', '.join(sorted([*LANE_TYPES, CROSSWALK_SUBTYPE]))})")
    return LANE_TYPES[name]


@dataclass(frozen=True)
class LineKind:
    """How one line string enters the map: as which polyline type, with which mark."""

    polyline_type: PolylineType
    mark_type: MarkType


def line_kind(attributes: dict[str, str], line_id: int, as_bound: bool, inverted: bool = False) -> LineKind:
    """The schema kind of a line string from its type/subtype/color tags. `as_bound`: it bounds a lanelet (a lane
    boundary, or a road edge where it is a kerb or wall); otherwise a standalone painted line is a ROAD_LINE.
    `inverted`: the lanelet uses the line against its direction, which swaps a one-sided mark's sides."""
    kind = attributes.get("type")
    if kind not in BOUND_TYPES:
        raise UnknownTag("unknown line type", f"line string {line_id} has type={kind!r} (known boundary types: "
                         f"{', '.join(sorted(BOUND_TYPES))})")
    if kind in PHYSICAL:
        return LineKind(PolylineType.ROAD_EDGE, MarkType.NONE)
    boundary = PolylineType.LANE_BOUNDARY if as_bound else PolylineType.ROAD_LINE
    if kind in UNPAINTED:
        return LineKind(boundary, MarkType.NONE)
    if kind == "bike_marking":
        return LineKind(boundary, MarkType.DASHED_WHITE)
    if kind in OTHER_BOUNDS:
        return LineKind(boundary, MarkType.UNKNOWN)
    subtype = attributes.get("subtype", "solid")
    if inverted:
        subtype = _MIRRORED.get(subtype, subtype)
    color = attributes.get("color", "white")
    mark = _MARKS.get((subtype, color))
    if mark is None:
        if subtype not in {s for s, _ in _MARKS}:
            raise UnknownTag("unknown line subtype", f"line string {line_id} ({kind}) has subtype={subtype!r}")
        mark = MarkType.UNKNOWN  # a known pattern in a colour the schema does not name
    return LineKind(boundary, mark)


def standalone_kind(attributes: dict[str, str]) -> PolylineType | None:
    """A line string no lanelet uses: a road edge (kerb, wall), a road line (paint), a stop sign, or nothing kept
    (virtual lines, stop lines, other signs and symbols: regulatory parts the schema has no polyline for)."""
    kind = attributes.get("type")
    if kind in PHYSICAL:
        return PolylineType.ROAD_EDGE
    if kind in PAINTED:
        return PolylineType.ROAD_LINE
    if kind == "traffic_sign" and attributes.get("subtype") in STOP_SIGN_SUBTYPES:
        return PolylineType.STOP_SIGN
    return None
