"""The schema v1 record: one scenario, normalized across datasets.

`ARRAY_FIELDS` is the single description of every array (dtype and symbolic shape); the codec, the validator, the
JSON dump and SCHEMA.md all follow it, so a field is added in one place.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from smartpretrain.schema.enums import FieldSource

SCHEMA_VERSION = (Path(__file__).with_name("VERSION")).read_text().strip()

# name -> (numpy dtype, symbolic shape). Symbols: A agents, T horizon (padded steps), M polylines, P map points,
# E map edges, X external links, S signal-controlled lanes, "M+1" polyline offsets; integers are fixed sizes.
ARRAY_FIELDS: dict[str, tuple[str, tuple[str | int, ...]]] = {
    # agents
    "agent_type": ("uint8", ("A",)),
    "category": ("uint8", ("A",)),
    "is_ego": ("bool", ("A",)),
    "is_focal": ("bool", ("A",)),
    "is_interest": ("bool", ("A",)),
    "difficulty": ("uint8", ("A",)),
    "position": ("float32", ("A", "T", 3)),
    "heading": ("float32", ("A", "T")),
    "velocity": ("float32", ("A", "T", 2)),
    "size": ("float32", ("A", "T", 3)),
    "valid": ("bool", ("A", "T")),
    # since 1.2: where heading / velocity hold a usable value (a subset of `valid`; see SCHEMA.md section 4)
    "heading_valid": ("bool", ("A", "T")),
    "velocity_valid": ("bool", ("A", "T")),
    # map polylines
    "map_points": ("float32", ("P", 3)),
    "polyline_offsets": ("int32", ("M+1",)),
    "polyline_type": ("uint8", ("M",)),
    "polyline_source_id": ("int64", ("M",)),
    "lane_type": ("uint8", ("M",)),
    "mark_type": ("uint8", ("M",)),
    "road_edge_type": ("uint8", ("M",)),
    "is_intersection": ("bool", ("M",)),
    "turn_direction": ("uint8", ("M",)),
    "has_traffic_control": ("bool", ("M",)),
    "speed_limit_mps": ("float32", ("M",)),
    # map connectivity
    "edge_index": ("int32", ("E", 2)),
    "edge_type": ("uint8", ("E",)),
    "external_edge_src": ("int32", ("X",)),
    "external_edge_type": ("uint8", ("X",)),
    "external_edge_target_id": ("int64", ("X",)),
    # dynamic map state (optional in v1: S = 0 when the source has none)
    "signal_lane": ("int32", ("S",)),
    "signal_stop_point": ("float32", ("S", 3)),
    "signal_state": ("uint8", ("T", "S")),
}

# Scalar / small metadata fields, in the order SCHEMA.md lists them.
META_FIELDS: tuple[str, ...] = (
    "schema_version",
    "dataset",
    "source_version",
    "split",
    "scenario_id",
    "city",
    "map_id",
    "dt",
    "num_native_steps",
    "current_step",
    "horizon",
    "start_timestamp_ns",
    "origin",
    "map_spacing_m",
    "track_filter",
    "field_sources",
    "converter",
    "source_attributes",
)

# Agent fields whose provenance (`FieldSource`) every scenario declares.
PROVENANCE_FIELDS: tuple[str, ...] = ("position_z", "heading", "velocity", "size")


def _empty(name: str) -> np.ndarray:
    dtype, shape = ARRAY_FIELDS[name]
    return np.zeros(tuple(1 if s == "M+1" else (s if isinstance(s, int) else 0) for s in shape), dtype=dtype)


def _array(name: str):
    return field(default_factory=lambda: _empty(name))


@dataclass(eq=False)
class Scenario:
    """One scenario. Coordinates are metres in the dataset's map frame minus `origin`; time is step index × dt."""

    dataset: str
    split: str
    scenario_id: str
    dt: float
    num_native_steps: int
    current_step: int
    horizon: int
    origin: np.ndarray  # float64 [3]
    schema_version: str = SCHEMA_VERSION
    source_version: str = ""
    city: str = ""
    map_id: str = ""
    start_timestamp_ns: int = 0
    map_spacing_m: float = 1.0
    track_filter: str = "all"
    field_sources: dict[str, int] = field(default_factory=dict)
    converter: dict[str, str] = field(default_factory=dict)
    source_attributes: dict[str, str] = field(default_factory=dict)
    track_id: list[str] = field(default_factory=list)
    agent_type: np.ndarray = _array("agent_type")
    category: np.ndarray = _array("category")
    is_ego: np.ndarray = _array("is_ego")
    is_focal: np.ndarray = _array("is_focal")
    is_interest: np.ndarray = _array("is_interest")
    difficulty: np.ndarray = _array("difficulty")
    position: np.ndarray = _array("position")
    heading: np.ndarray = _array("heading")
    velocity: np.ndarray = _array("velocity")
    size: np.ndarray = _array("size")
    valid: np.ndarray = _array("valid")
    heading_valid: np.ndarray = _array("heading_valid")
    velocity_valid: np.ndarray = _array("velocity_valid")
    map_points: np.ndarray = _array("map_points")
    polyline_offsets: np.ndarray = _array("polyline_offsets")
    polyline_type: np.ndarray = _array("polyline_type")
    polyline_source_id: np.ndarray = _array("polyline_source_id")
    lane_type: np.ndarray = _array("lane_type")
    mark_type: np.ndarray = _array("mark_type")
    road_edge_type: np.ndarray = _array("road_edge_type")
    is_intersection: np.ndarray = _array("is_intersection")
    turn_direction: np.ndarray = _array("turn_direction")
    has_traffic_control: np.ndarray = _array("has_traffic_control")
    speed_limit_mps: np.ndarray = _array("speed_limit_mps")
    edge_index: np.ndarray = _array("edge_index")
    edge_type: np.ndarray = _array("edge_type")
    external_edge_src: np.ndarray = _array("external_edge_src")
    external_edge_type: np.ndarray = _array("external_edge_type")
    external_edge_target_id: np.ndarray = _array("external_edge_target_id")
    signal_lane: np.ndarray = _array("signal_lane")
    signal_stop_point: np.ndarray = _array("signal_stop_point")
    signal_state: np.ndarray = _array("signal_state")

    def __post_init__(self) -> None:
        if self.signal_state.shape == (0, 0) and self.horizon > 0:  # default: no signals, one row per step
            self.signal_state = np.zeros((self.horizon, 0), dtype=np.uint8)
        # Not given (a reader whose dataset measures the field, or a record older than 1.2): usable wherever the
        # agent is observed, unless the field is ABSENT.
        for name, field_name in (("heading_valid", "heading"), ("velocity_valid", "velocity")):
            if getattr(self, name).shape != self.valid.shape:
                usable = self.valid.copy() if self.field_sources.get(field_name) != FieldSource.ABSENT else \
                    np.zeros_like(self.valid)
                setattr(self, name, usable)

    @property
    def num_agents(self) -> int:
        return len(self.track_id)

    @property
    def num_polylines(self) -> int:
        return int(self.polyline_offsets.shape[0]) - 1

    def polyline(self, index: int) -> np.ndarray:
        """Points [n,3] of one polyline (a view, not a copy)."""
        start, end = self.polyline_offsets[index], self.polyline_offsets[index + 1]
        return self.map_points[start:end]

    def world_position(self) -> np.ndarray:
        """Agent positions in the source frame (float64), origin added back; padded steps stay zero."""
        world = self.position.astype(np.float64) + self.origin
        world[~self.valid] = 0.0
        return world

    def meta(self) -> dict:
        """Metadata as plain JSON/msgpack-safe values."""
        out = {}
        for name in META_FIELDS:
            value = getattr(self, name)
            if name == "origin":
                value = [float(v) for v in value]
            elif name == "field_sources":
                value = {k: int(v) for k, v in value.items()}
            out[name] = value
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)
