"""QCNet's categorical inputs under each parity mode: table sizes and the code each schema value gets.

`project` reads the schema's own enums (11 agent types, the 16 mark types + road edge / crosswalk / centreline
point types, intersection NO/YES/NONE). `official` uses the official AV2 vocabularies
(datasets/argoverse_v2_dataset.py: 10 agent types, 17 point types, is_intersection in the order True/False/None),
so that the embedding tables have the official shapes and an official checkpoint loads row for row. Schema values
the official lists lack map onto its nearest meaning: agent type OTHER → unknown; WOMD's PASSING_DOUBLE_YELLOW →
UNKNOWN (the official types say which side is dashed, that one does not); road edges → NONE (an AV2 lane
boundary on a road edge is an unmarked one). Polygon types, sides and polygon relations are the same lists in
both modes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.schema import AgentType, MarkType
from smartpretrain.train.backbones.parity import DEFAULT_PARITY, check_parity
from smartpretrain.train.backbones.qcnet.polygons import (
    INTERSECTION_NO,
    INTERSECTION_NONE,
    INTERSECTION_YES,
    NUM_INTERSECTION,
    NUM_POINT_TYPES,
    POINT_CENTERLINE,
    POINT_CROSSWALK,
    POINT_ROAD_EDGE,
)

NUM_AGENT_TYPES = len(AgentType)

OFFICIAL_AGENT_TYPES = ("vehicle", "pedestrian", "motorcyclist", "cyclist", "bus", "static", "background",
                        "construction", "riderless_bicycle", "unknown")
OFFICIAL_POINT_TYPES = ("DASH_SOLID_YELLOW", "DASH_SOLID_WHITE", "DASHED_WHITE", "DASHED_YELLOW",
                        "DOUBLE_SOLID_YELLOW", "DOUBLE_SOLID_WHITE", "DOUBLE_DASH_YELLOW", "DOUBLE_DASH_WHITE",
                        "SOLID_YELLOW", "SOLID_WHITE", "SOLID_DASH_WHITE", "SOLID_DASH_YELLOW", "SOLID_BLUE", "NONE",
                        "UNKNOWN", "CROSSWALK", "CENTERLINE")
OFFICIAL_INTERSECTION = (True, False, None)

# Project point types that are not a MarkType name, and MarkType names the official list lacks.
_POINT_NAMES = {POINT_ROAD_EDGE: "NONE", POINT_CROSSWALK: "CROSSWALK", POINT_CENTERLINE: "CENTERLINE",
                int(MarkType.PASSING_DOUBLE_YELLOW): "UNKNOWN"}


def _agent_codes() -> np.ndarray:
    codes = np.empty(NUM_AGENT_TYPES, dtype=np.int64)
    for kind in AgentType:
        name = kind.name.lower()
        codes[int(kind)] = OFFICIAL_AGENT_TYPES.index(name if name in OFFICIAL_AGENT_TYPES else "unknown")
    return codes


def _point_codes() -> np.ndarray:
    codes = np.empty(NUM_POINT_TYPES, dtype=np.int64)
    for code in range(NUM_POINT_TYPES):
        name = _POINT_NAMES.get(code) or MarkType(code).name
        codes[code] = OFFICIAL_POINT_TYPES.index(name)
    return codes


def _intersection_codes() -> np.ndarray:
    codes = np.empty(NUM_INTERSECTION, dtype=np.int64)
    for code, meaning in ((INTERSECTION_YES, True), (INTERSECTION_NO, False), (INTERSECTION_NONE, None)):
        codes[code] = OFFICIAL_INTERSECTION.index(meaning)
    return codes


@dataclass(frozen=True)
class Vocabulary:
    """Table sizes and the lookup from project codes (polygons.py, schema enums) to this mode's codes."""

    num_agent_types: int
    num_point_types: int
    num_intersection: int
    agent_codes: np.ndarray  # [NUM_AGENT_TYPES] project agent type → code
    point_codes: np.ndarray  # [NUM_POINT_TYPES]
    intersection_codes: np.ndarray  # [NUM_INTERSECTION]


PROJECT = Vocabulary(NUM_AGENT_TYPES, NUM_POINT_TYPES, NUM_INTERSECTION, np.arange(NUM_AGENT_TYPES),
                     np.arange(NUM_POINT_TYPES), np.arange(NUM_INTERSECTION))
OFFICIAL = Vocabulary(len(OFFICIAL_AGENT_TYPES), len(OFFICIAL_POINT_TYPES), len(OFFICIAL_INTERSECTION),
                      _agent_codes(), _point_codes(), _intersection_codes())


def vocabulary(parity: str = DEFAULT_PARITY) -> Vocabulary:
    return OFFICIAL if check_parity(parity, "qcnet") == "official" else PROJECT
