"""The closed convex outline of a set of map points: how a Lyft junction, which the map gives no outline of its
own, becomes a polyline (the hull of its lanes' boundaries)."""

from __future__ import annotations

import numpy as np


def _chain(points: np.ndarray) -> list[int]:
    """One half of Andrew's monotone chain over points sorted by x, then y: indices of the hull's vertices."""
    hull: list[int] = []
    for i in range(len(points)):
        while len(hull) >= 2:
            a, b = points[hull[-2], :2], points[hull[-1], :2]
            if (b[0] - a[0]) * (points[i, 1] - a[1]) - (b[1] - a[1]) * (points[i, 0] - a[0]) > 0:
                break
            hull.pop()
        hull.append(i)
    return hull


def convex_outline(points: np.ndarray) -> np.ndarray:
    """Closed convex hull [n+1, 3] (counter-clockwise) of points [k, 3] in x, y; z of the hull vertices."""
    order = np.lexsort((points[:, 1], points[:, 0]))
    pts = points[order]
    _, first = np.unique(pts[:, :2], axis=0, return_index=True)
    pts = pts[np.sort(first)]
    if len(pts) < 3:
        return np.concatenate([pts, pts[:1]])
    lower = _chain(pts)
    upper = [len(pts) - 1 - i for i in _chain(pts[::-1])]
    ring = pts[lower[:-1] + upper[:-1]]
    return np.concatenate([ring, ring[:1]])
