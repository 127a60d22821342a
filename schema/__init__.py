"""Schema v1: the normalized scenario record shared by every dataset, and its byte encoding."""

from .codec import DEFAULT_CODEC, DecodeError, decode, encode
from .enums import (
    AgentType,
    EdgeType,
    FieldSource,
    LaneType,
    MarkType,
    PolylineType,
    RoadEdgeType,
    SignalState,
    TrackCategory,
    TurnDirection,
)
from .scenario import ARRAY_FIELDS, META_FIELDS, SCHEMA_VERSION, Scenario
from .validate import ValidationError, validate
from .versioning import SchemaVersionError, check_compatible

__all__ = [
    "ARRAY_FIELDS",
    "DEFAULT_CODEC",
    "META_FIELDS",
    "SCHEMA_VERSION",
    "AgentType",
    "DecodeError",
    "EdgeType",
    "FieldSource",
    "LaneType",
    "MarkType",
    "PolylineType",
    "RoadEdgeType",
    "Scenario",
    "SchemaVersionError",
    "SignalState",
    "TrackCategory",
    "TurnDirection",
    "ValidationError",
    "check_compatible",
    "decode",
    "encode",
    "validate",
]
