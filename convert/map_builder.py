"""Collects a scenario's map polylines and typed links in source terms, then emits schema arrays.

Readers add polylines in world coordinates and link them by index; resampling, origin subtraction and
dtype conversion happen once, vectorized, in `build`, so every dataset gets the same map contract.
"""

from __future__ import annotations

import numpy as np

from ..schema import EdgeType, PolylineType
from .geometry import resample_polylines

_ATTRS = ("polyline_type", "polyline_source_id", "lane_type", "mark_type", "road_edge_type", "is_intersection",
          "turn_direction", "has_traffic_control", "speed_limit_mps")
_DTYPES = {"polyline_type": np.uint8, "polyline_source_id": np.int64, "lane_type": np.uint8,
           "mark_type": np.uint8, "road_edge_type": np.uint8, "is_intersection": bool,
           "turn_direction": np.uint8, "has_traffic_control": bool, "speed_limit_mps": np.float32}


class MapBuilder:
    def __init__(self) -> None:
        self._points: list[np.ndarray] = []
        self._attrs: dict[str, list] = {name: [] for name in _ATTRS}
        self._edges: list[tuple[int, int, int]] = []
        self._external: list[tuple[int, int, int]] = []

    def __len__(self) -> int:
        return len(self._points)

    def add(self, points: np.ndarray, polyline_type: PolylineType, source_id: int, *, lane_type: int = 0,
            mark_type: int = 0, road_edge_type: int = 0, is_intersection: bool = False, turn_direction: int = 0,
            has_traffic_control: bool = False, speed_limit_mps: float = float("nan")) -> int:
        """Add one polyline [n,3] (world frame, float64, n >= 1) and return its index."""
        self._points.append(points)
        for name, value in zip(_ATTRS, (int(polyline_type), int(source_id), int(lane_type), int(mark_type),
                                        int(road_edge_type), bool(is_intersection), int(turn_direction),
                                        bool(has_traffic_control), float(speed_limit_mps))):
            self._attrs[name].append(value)
        return len(self._points) - 1

    def link(self, src: int, relation: EdgeType, dst: int) -> None:
        self._edges.append((src, dst, int(relation)))

    def link_external(self, src: int, relation: EdgeType, target_source_id: int) -> None:
        """A link to a map element outside this scenario's map: kept by source id, since no index exists."""
        self._external.append((src, int(target_source_id), int(relation)))

    def build(self, origin: np.ndarray, spacing: float, tolerance: float) -> dict[str, np.ndarray]:
        counts = [len(p) for p in self._points]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        raw = np.concatenate(self._points) if self._points else np.zeros((0, 3))
        points, new_offsets = resample_polylines(raw, offsets, spacing, tolerance)
        out: dict[str, np.ndarray] = {
            "map_points": (points - origin).astype(np.float32),
            "polyline_offsets": new_offsets.astype(np.int32),
        }
        for name in _ATTRS:
            out[name] = np.asarray(self._attrs[name], dtype=_DTYPES[name])
        edges = np.asarray(self._edges, dtype=np.int64).reshape(-1, 3)
        out["edge_index"] = edges[:, :2].astype(np.int32)
        out["edge_type"] = edges[:, 2].astype(np.uint8)
        external = np.asarray(self._external, dtype=np.int64).reshape(-1, 3)
        out["external_edge_src"] = external[:, 0].astype(np.int32)
        out["external_edge_target_id"] = external[:, 1]
        out["external_edge_type"] = external[:, 2].astype(np.uint8)
        return out
