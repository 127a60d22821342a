"""lanelet2's tags in schema terms, case by case (LinestringTagging.md / LaneletAndAreaTagging.md)."""

from __future__ import annotations

import pytest
from smartpretrain.convert.interaction.tags import UnknownTag, lane_type, line_kind, standalone_kind
from smartpretrain.schema import LaneType, MarkType, PolylineType


@pytest.mark.parametrize("tags,inverted,expected", [
    ({"type": "line_thin", "subtype": "dashed"}, False, (PolylineType.LANE_BOUNDARY, MarkType.DASHED_WHITE)),
    ({"type": "line_thick", "subtype": "solid_solid", "color": "yellow"}, False,
     (PolylineType.LANE_BOUNDARY, MarkType.DOUBLE_SOLID_YELLOW)),
    ({"type": "line_thin", "subtype": "dashed_solid", "color": "yellow"}, False,
     (PolylineType.LANE_BOUNDARY, MarkType.DASH_SOLID_YELLOW)),
    # a one-sided mark seen from the lanelet that uses the line inverted has its sides swapped
    ({"type": "line_thin", "subtype": "dashed_solid", "color": "yellow"}, True,
     (PolylineType.LANE_BOUNDARY, MarkType.SOLID_DASH_YELLOW)),
    ({"type": "line_thin", "subtype": "solid_dashed"}, True, (PolylineType.LANE_BOUNDARY, MarkType.DASH_SOLID_WHITE)),
    ({"type": "line_thin", "subtype": "solid", "color": "red"}, False, (PolylineType.LANE_BOUNDARY, MarkType.UNKNOWN)),
    ({"type": "virtual"}, False, (PolylineType.LANE_BOUNDARY, MarkType.NONE)),
    ({"type": "curbstone", "subtype": "high"}, False, (PolylineType.ROAD_EDGE, MarkType.NONE)),
    ({"type": "road_border"}, False, (PolylineType.ROAD_EDGE, MarkType.NONE)),
    ({"type": "bike_marking"}, False, (PolylineType.LANE_BOUNDARY, MarkType.DASHED_WHITE)),
    ({"type": "zebra_marking"}, False, (PolylineType.LANE_BOUNDARY, MarkType.UNKNOWN)),
])
def test_bound_tags_become_a_polyline_kind_and_mark(tags: dict, inverted: bool, expected: tuple) -> None:
    kind = line_kind(tags, 7, as_bound=True, inverted=inverted)
    assert (kind.polyline_type, kind.mark_type) == expected


def test_a_painted_line_no_lanelet_uses_is_a_road_line() -> None:
    assert line_kind({"type": "line_thin", "subtype": "solid"}, 7, as_bound=False).polyline_type == \
        PolylineType.ROAD_LINE
    assert standalone_kind({"type": "curbstone", "subtype": "low"}) == PolylineType.ROAD_EDGE
    assert standalone_kind({"type": "traffic_sign", "subtype": "usR1-1"}) == PolylineType.STOP_SIGN
    assert standalone_kind({"type": "traffic_sign", "subtype": "usR5-1"}) is None
    assert standalone_kind({"type": "stop_line"}) is None and standalone_kind({"type": "virtual"}) is None


def test_lanelet_subtypes_and_unknown_tags() -> None:
    assert lane_type("road", 1) == LaneType.VEHICLE and lane_type(None, 1) == LaneType.VEHICLE
    assert lane_type("highway", 1) == LaneType.FREEWAY and lane_type("bus_lane", 1) == LaneType.BUS
    assert lane_type("bicycle_lane", 1) == LaneType.BIKE and lane_type("walkway", 1) == LaneType.NONE
    with pytest.raises(UnknownTag, match="lanelet 12 has subtype='tramway'"):
        lane_type("tramway", 12)
    with pytest.raises(UnknownTag, match="line string 5 has type='laser'"):
        line_kind({"type": "laser"}, 5, as_bound=True)
    with pytest.raises(UnknownTag, match="subtype='zigzag'"):
        line_kind({"type": "line_thin", "subtype": "zigzag"}, 5, as_bound=True)
