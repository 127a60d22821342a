"""Collects a scenario's map polylines and typed links in source terms, then emits schema arrays.

Readers add polylines in world coordinates (one at a time, or a block of many at once, which is what keeps a
400-polyline map cheap) and link them by index; resampling, origin subtraction and dtype conversion happen once,
vectorized, in `build`, so every dataset gets the same map contract.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.bounds import check_map_points
from smartpretrain.convert.geometry import resample_polylines
from smartpretrain.schema import EdgeType, PolylineType

# attribute -> (dtype, value for polylines that do not carry it)
_ATTRS: dict[str, tuple[type, object]] = {
    "polyline_type": (np.uint8, None),
    "polyline_source_id": (np.int64, None),
    "lane_type": (np.uint8, 0),
    "mark_type": (np.uint8, 0),
    "road_edge_type": (np.uint8, 0),
    "is_intersection": (bool, False),
    "turn_direction": (np.uint8, 0),
    "has_traffic_control": (bool, False),
    "speed_limit_mps": (np.float32, float("nan")),
}


class MapBuilder:
    def __init__(self) -> None:
        self._points: list[np.ndarray] = []
        self._counts: list[np.ndarray] = []
        self._attrs: dict[str, list[np.ndarray]] = {name: [] for name in _ATTRS}
        self._size = 0
        self._edges: list[np.ndarray] = []
        # (src, target source id, relation): single links as tuples (cheap to append), flushed into the blocks
        # whenever a block is added, so the order of all calls is kept.
        self._external: list[tuple[int, int, int]] = []
        self._external_blocks: list[np.ndarray] = []

    def __len__(self) -> int:
        return self._size

    def extend(self, points: np.ndarray, counts: np.ndarray, polyline_type: PolylineType | np.ndarray,
               source_id: np.ndarray, **attrs: np.ndarray | float | int) -> np.ndarray:
        """Add a block of polylines: concatenated world points [P,3] with `counts` points each (all >= 1).

        Attributes are arrays (one value per polyline) or scalars; returns the new polylines' indices.
        """
        counts = np.asarray(counts, dtype=np.int64)
        n = len(counts)
        unknown = set(attrs) - set(_ATTRS)
        if unknown:
            raise TypeError(f"unknown polyline attributes {sorted(unknown)}")
        values = {"polyline_type": polyline_type, "polyline_source_id": source_id, **attrs}
        for name, (dtype, default) in _ATTRS.items():
            value = values.get(name, default)
            self._attrs[name].append(np.broadcast_to(np.asarray(value, dtype=dtype), (n,)))
        self._points.append(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        self._counts.append(counts)
        first = self._size
        self._size += n
        return np.arange(first, self._size)

    def add(self, points: np.ndarray, polyline_type: PolylineType, source_id: int, **attrs: float | int) -> int:
        """Add one polyline [n,3] (world frame, n >= 1) and return its index."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return int(self.extend(points, [len(points)], polyline_type, [source_id], **attrs)[0])

    def link(self, src: int | np.ndarray, relation: EdgeType, dst: int | np.ndarray) -> None:
        """Typed edges src -> dst (scalars or equal-length index arrays)."""
        src, dst = np.broadcast_arrays(np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64))
        block = np.stack([src.ravel(), dst.ravel(), np.full(src.size, int(relation))], axis=1)
        self._edges.append(block)

    def link_typed(self, src: np.ndarray, relation: np.ndarray, dst: np.ndarray) -> None:
        """Edges src -> dst whose relation differs per edge (equal-length arrays), kept in this order."""
        src, relation, dst = np.broadcast_arrays(np.asarray(src, dtype=np.int64), np.asarray(relation, np.int64),
                                                 np.asarray(dst, dtype=np.int64))
        self._edges.append(np.stack([src.ravel(), dst.ravel(), relation.ravel()], axis=1))

    def link_external(self, src: int, relation: EdgeType, target_source_id: int) -> None:
        """A link to a map element outside this scenario's map: kept by source id, since no index exists."""
        self._external.append((src, int(target_source_id), int(relation)))

    def link_external_many(self, src: np.ndarray, relation: np.ndarray, target_source_id: np.ndarray) -> None:
        """`link_external` for equal-length arrays (relations may differ per link), in their order."""
        src, relation, target = np.broadcast_arrays(np.asarray(src, dtype=np.int64), np.asarray(relation, np.int64),
                                                    np.asarray(target_source_id, dtype=np.int64))
        if src.size:
            self._flush_external()
            self._external_blocks.append(np.stack([src.ravel(), target.ravel(), relation.ravel()], axis=1))

    def _flush_external(self) -> None:
        if self._external:
            self._external_blocks.append(np.asarray(self._external, dtype=np.int64).reshape(-1, 3))
            self._external = []

    def build(self, origin: np.ndarray, spacing: float, tolerance: float) -> dict[str, np.ndarray]:
        counts = np.concatenate(self._counts) if self._counts else np.zeros(0, dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        if len(self._points) == 1:  # one block (the WOMD reader): no copy
            raw = self._points[0]
        else:
            raw = np.concatenate(self._points) if self._points else np.zeros((0, 3))
        source_ids = self._attrs["polyline_source_id"]
        check_map_points(raw, offsets, np.concatenate(source_ids) if source_ids else np.zeros(0, np.int64), origin)
        points, new_offsets = resample_polylines(raw, offsets, spacing, tolerance)
        np.subtract(points, origin, out=points)  # resample_polylines returns a new array: ours to change
        out: dict[str, np.ndarray] = {
            "map_points": points.astype(np.float32),
            "polyline_offsets": new_offsets.astype(np.int32),
        }
        for name, (dtype, _) in _ATTRS.items():
            parts = self._attrs[name]
            out[name] = np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype)
        edges = np.concatenate(self._edges) if self._edges else np.zeros((0, 3), dtype=np.int64)
        out["edge_index"] = edges[:, :2].astype(np.int32)
        out["edge_type"] = edges[:, 2].astype(np.uint8)
        self._flush_external()
        blocks = self._external_blocks
        external = np.concatenate(blocks) if blocks else np.zeros((0, 3), dtype=np.int64)
        out["external_edge_src"] = external[:, 0].astype(np.int32)
        out["external_edge_target_id"] = external[:, 1]
        out["external_edge_type"] = external[:, 2].astype(np.uint8)
        return out
