"""Which lanes of a city lie near a scenario's agents: a uniform grid over the lane bounding boxes, then an exact
box-to-points distance test."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRID_CELL_M = 64.0  # lane segments are ~10-60 m: each lands in 1-4 cells, a 100 m query touches ~25 cells


@dataclass
class LaneGrid:
    """Uniform grid over lane bounding boxes: cell -> lanes whose bbox overlaps it (CSR via sorted keys)."""

    cell: float
    x0: float
    y0: float
    nx: int
    ny: int
    keys: np.ndarray  # int64 [K] sorted cell keys (ix * ny + iy)
    lanes: np.ndarray  # int64 [K] lane index per key

    @classmethod
    def build(cls, bbox: np.ndarray, cell: float = GRID_CELL_M) -> LaneGrid:
        if len(bbox) == 0:
            empty = np.zeros(0, dtype=np.int64)
            return cls(cell, 0.0, 0.0, 1, 1, empty, empty)
        x0, y0 = float(bbox[:, 0].min()), float(bbox[:, 1].min())
        ix0 = np.floor((bbox[:, 0] - x0) / cell).astype(np.int64)
        iy0 = np.floor((bbox[:, 1] - y0) / cell).astype(np.int64)
        ix1 = np.floor((bbox[:, 2] - x0) / cell).astype(np.int64)
        iy1 = np.floor((bbox[:, 3] - y0) / cell).astype(np.int64)
        nx, ny = int(ix1.max()) + 1, int(iy1.max()) + 1
        wx, wy = ix1 - ix0 + 1, iy1 - iy0 + 1
        per_lane = wx * wy
        lane = np.repeat(np.arange(len(bbox)), per_lane)
        j = np.arange(int(per_lane.sum())) - np.repeat(np.cumsum(per_lane) - per_lane, per_lane)
        ix = ix0[lane] + j // wy[lane]
        iy = iy0[lane] + j % wy[lane]
        keys = ix * ny + iy
        order = np.argsort(keys, kind="stable")
        return cls(cell, x0, y0, nx, ny, keys[order], lane[order])

    def candidates(self, points_xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted lane indices in cells within `radius` of a point (a superset of the exact answer)."""
        if len(points_xy) == 0 or len(self.keys) == 0:
            return np.zeros(0, dtype=np.int64)
        ix = np.floor((points_xy[:, 0] - self.x0) / self.cell).astype(np.int64)
        iy = np.floor((points_xy[:, 1] - self.y0) / self.cell).astype(np.int64)
        k = math.ceil(radius / self.cell)
        inside = (ix >= -k) & (ix < self.nx + k) & (iy >= -k) & (iy < self.ny + k)
        span = self.ny + 2 * k + 1  # keys over the grid grown by k, so a 1-D unique finds the distinct cells
        cells = np.unique((ix[inside] + k) * span + (iy[inside] + k))
        cx, cy = cells // span - k, cells % span - k
        d = np.arange(-k, k + 1)
        ax = (cx[:, None] + np.repeat(d, len(d))[None, :]).ravel()
        ay = (cy[:, None] + np.tile(d, len(d))[None, :]).ravel()
        inside = (ax >= 0) & (ax < self.nx) & (ay >= 0) & (ay < self.ny)
        wanted = np.unique(ax[inside] * self.ny + ay[inside])
        lo = np.searchsorted(self.keys, wanted, side="left")
        hi = np.searchsorted(self.keys, wanted, side="right")
        n = hi - lo
        if n.sum() == 0:
            return np.zeros(0, dtype=np.int64)
        idx = np.repeat(lo - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
        return np.unique(self.lanes[idx])



CLUSTER_M = 10.0  # points are grouped in cells this size for the exact box-distance test


def _box_distance(box: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Distance from boxes [C,1,4] to points [1,K] (broadcast), 0 inside."""
    dx = np.maximum(np.maximum(box[..., 0] - px, px - box[..., 2]), 0.0)
    dy = np.maximum(np.maximum(box[..., 1] - py, py - box[..., 3]), 0.0)
    return np.hypot(dx, dy)


def boxes_near_points(box: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
    """Mask [C]: box within `radius` of at least one point (exact).

    The points are grouped into 10 m cells, each with its tight bounding box Q: a lane box is near every point
    of Q when it is near Q's farthest corner (distance to a box is convex, so its maximum over Q is at a corner),
    near none when it is farther than `radius` from Q itself; only the few undecided (lane, Q) pairs are checked
    point by point. That keeps the test at ~C x clusters instead of C x points.
    """
    near = np.zeros(len(box), dtype=bool)
    if len(box) == 0 or len(points) == 0:
        return near
    key = np.floor(points / CLUSTER_M).astype(np.int64)
    key = key[:, 0] * 1_000_003 + key[:, 1]
    order = np.argsort(key, kind="stable")
    pts, key = points[order], key[order]
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    q = np.stack([np.minimum.reduceat(pts[:, 0], starts), np.minimum.reduceat(pts[:, 1], starts),
                  np.maximum.reduceat(pts[:, 0], starts), np.maximum.reduceat(pts[:, 1], starts)], axis=1)
    b = box[:, None, :]
    # box-to-box distance (lower bound) and distance to the farthest corner of Q (upper bound)
    gx = np.maximum(np.maximum(b[..., 0] - q[None, :, 2], q[None, :, 0] - b[..., 2]), 0.0)
    gy = np.maximum(np.maximum(b[..., 1] - q[None, :, 3], q[None, :, 1] - b[..., 3]), 0.0)
    lower = np.hypot(gx, gy)
    upper = np.maximum(np.maximum(_box_distance(b, q[None, :, 0], q[None, :, 1]),
                                  _box_distance(b, q[None, :, 2], q[None, :, 3])),
                       np.maximum(_box_distance(b, q[None, :, 0], q[None, :, 3]),
                                  _box_distance(b, q[None, :, 2], q[None, :, 1])))
    near = (upper <= radius).any(axis=1)
    undecided = (lower <= radius) & ~near[:, None]
    lanes, clusters = np.nonzero(undecided)
    if len(lanes):
        ends = np.append(starts[1:], len(pts))
        n = ends[clusters] - starts[clusters]
        point = np.repeat(starts[clusters] - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
        lane = np.repeat(lanes, n)
        d = _box_distance(box[lane], pts[point, 0], pts[point, 1])
        near[np.unique(lane[d <= radius])] = True
    return near

