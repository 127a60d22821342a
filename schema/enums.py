"""Enumerations of schema v1.

The integer values are part of the public format (they are what a shard stores): never renumber a member, only
append. Each enum is a superset of what the three source datasets distinguish, so that no source label is lost.
"""

from __future__ import annotations

from enum import IntEnum


class AgentType(IntEnum):
    """Object class of a track (AV2's ten types, WOMD's four, AV1's none)."""

    UNKNOWN = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    MOTORCYCLIST = 3
    CYCLIST = 4
    BUS = 5
    STATIC = 6
    BACKGROUND = 7
    CONSTRUCTION = 8
    RIDERLESS_BICYCLE = 9
    OTHER = 10


class TrackCategory(IntEnum):
    """Data-quality / scoring label of a track (AV2's TrackCategory; WOMD tracks_to_predict maps to SCORED)."""

    FRAGMENT = 0
    UNSCORED = 1
    SCORED = 2
    FOCAL = 3


class PolylineType(IntEnum):
    """What a map polyline is."""

    LANE_CENTERLINE = 0
    LANE_BOUNDARY = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    CROSSWALK = 4
    STOP_SIGN = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7
    DRIVABLE_AREA = 8


class LaneType(IntEnum):
    """Who may use a lane (AV2 VEHICLE/BIKE/BUS; WOMD freeway/surface street/bike lane)."""

    NONE = 0  # not a lane, or the source does not say
    VEHICLE = 1
    BIKE = 2
    BUS = 3
    FREEWAY = 4
    SURFACE_STREET = 5


class MarkType(IntEnum):
    """Painted marking of a lane boundary or road line (AV2 LaneMarkType plus WOMD's road-line types)."""

    NONE = 0
    UNKNOWN = 1
    DASH_SOLID_YELLOW = 2
    DASH_SOLID_WHITE = 3
    DASHED_WHITE = 4
    DASHED_YELLOW = 5
    DOUBLE_SOLID_YELLOW = 6
    DOUBLE_SOLID_WHITE = 7
    DOUBLE_DASH_YELLOW = 8
    DOUBLE_DASH_WHITE = 9
    SOLID_YELLOW = 10
    SOLID_WHITE = 11
    SOLID_DASH_WHITE = 12
    SOLID_DASH_YELLOW = 13
    SOLID_BLUE = 14
    PASSING_DOUBLE_YELLOW = 15


class EdgeType(IntEnum):
    """Relation of a map edge (src, dst): 'dst is the <relation> of src'."""

    PREDECESSOR = 0
    SUCCESSOR = 1
    LEFT_NEIGHBOR = 2
    RIGHT_NEIGHBOR = 3
    LEFT_BOUNDARY = 4
    RIGHT_BOUNDARY = 5
    CONTROLS = 6  # src (a stop sign / signal) controls lane dst


class TurnDirection(IntEnum):
    """Turn of a lane segment (AV1 turn_direction)."""

    NONE = 0
    LEFT = 1
    RIGHT = 2
    UNKNOWN = 3


class RoadEdgeType(IntEnum):
    """Kind of a road edge (WOMD)."""

    UNKNOWN = 0
    BOUNDARY = 1
    MEDIAN = 2


class SignalState(IntEnum):
    """Traffic-light state of a controlled lane at one step (WOMD's TrafficSignalLaneState order)."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


class FieldSource(IntEnum):
    """Where an agent field's values come from; recorded per scenario in `field_sources`."""

    SOURCE = 0  # given by the dataset
    DERIVED = 1  # computed by the converter (e.g. finite differences)
    ABSENT = 2  # the dataset has no such field: values are zero and must not be used
