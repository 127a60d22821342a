"""Schema v1: the normalized scenario record shared by every dataset, and its byte encoding."""

from smartpretrain.schema.codec import DEFAULT_CODEC, DecodeError, decode, encode
from smartpretrain.schema.enums import (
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
from smartpretrain.schema.scenario import ARRAY_FIELDS, META_FIELDS, SCHEMA_VERSION, Scenario
from smartpretrain.schema.validate import ValidationError, validate
from smartpretrain.schema.versioning import SchemaVersionError, check_compatible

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
