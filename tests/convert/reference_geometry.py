"""Brute-force point-to-polyline geometry: the independent reference for map tests."""

from __future__ import annotations

import numpy as np


def point_to_polyline(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brute force: distance of each point to a polyline, and its arc-length position along it."""
    if len(line) == 1:
        return np.linalg.norm(points - line[0], axis=1), np.zeros(len(points))
    a, b = line[:-1], line[1:]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=1)
    start_arc = np.concatenate([[0], np.cumsum(seg_len)[:-1]])
    best_d = np.full(len(points), np.inf)
    best_s = np.zeros(len(points))
    for i in range(len(a)):
        denom = max(seg_len[i] ** 2, 1e-18)
        t = np.clip(((points - a[i]) @ ab[i]) / denom, 0, 1)
        d = np.linalg.norm(points - (a[i] + t[:, None] * ab[i]), axis=1)
        better = d < best_d - 1e-12
        best_d[better] = d[better]
        best_s[better] = start_arc[i] + t[better] * seg_len[i]
    return best_d, best_s
