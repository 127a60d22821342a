"""A pedestrian crossing as QCNet reads it: its two long edges, where walking starts and ends, and a centre line.

The schema stores a crossing as one closed outline (SCHEMA.md: AV2's edge1 forward, then edge2 backward, back to
edge1's start; WOMD's polygons are closed outlines too), resampled to the map spacing with its corners kept. The
edges come back out of it at its corners: the outline's first point is a corner, the three sharpest turns after
it are the others, so edge1 = first side, edge2 = third side reversed (both then run the same way).

From the edges, as the official preprocessing (QCNet's datasets/argoverse_v2_dataset.py): walking starts at the
midpoint of the edges' first points and ends at the midpoint of their last points; the edge on the left of that
direction (tested with edge1's midpoint) is the left boundary; the centre line is av2's midpoint line of the two
boundaries (each resampled to n points equally spaced along its 3-D arc, then averaged) with n = ⌈|end − start| /
2 m⌉ + 1 (3-D distance). Positions are 3-D here; the polygons use x, y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CENTRE_SPACING_M = 2.0  # the official centre line: a point every ~2 m
CORNERS = 4


@dataclass
class Crossing:
    start: np.ndarray  # [3] midpoint of the edges' first points
    end: np.ndarray  # [3] midpoint of their last points
    left: np.ndarray  # [n, 3] the edge on the left walking start → end
    right: np.ndarray  # [m, 3]
    centre: np.ndarray  # [k, 3] midpoint line of left and right


def split_outline(outline: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(edge1, edge2) of a closed crossing outline [P, 3] (module doc); None when it has fewer than 4 corners."""
    if len(outline) and not np.array_equal(outline[0], outline[-1]):
        outline = np.concatenate([outline, outline[:1]])
    if len(outline) < CORNERS + 1:
        return None
    incoming = outline[1:-1, :2] - outline[:-2, :2]
    outgoing = outline[2:, :2] - outline[1:-1, :2]
    cross = incoming[:, 0] * outgoing[:, 1] - incoming[:, 1] * outgoing[:, 0]
    turn = np.abs(np.arctan2(cross, (incoming * outgoing).sum(-1)))  # at vertices 1 .. P-2
    corners = np.sort(np.argsort(-turn, kind="stable")[:CORNERS - 1] + 1)
    first, second, third = (int(c) for c in corners)
    return outline[:first + 1], outline[second:third + 1][::-1]


def interp_arc(points: np.ndarray, count: int) -> np.ndarray:
    """`count` points equally spaced along the arc of `points` [n, d], both ends included (av2's interp_arc)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    where = np.linspace(0.0, 1.0, count) * arc[-1]
    return np.stack([np.interp(where, arc, points[:, d]) for d in range(points.shape[1])], axis=-1)


def midpoint_line(left: np.ndarray, right: np.ndarray, count: int) -> np.ndarray:
    """av2's compute_midpoint_line for boundaries of two or more points: the mean of both resampled to `count`."""
    return (interp_arc(left, count) + interp_arc(right, count)) / 2.0


def crossing(edge1: np.ndarray, edge2: np.ndarray) -> Crossing:
    """Walking direction, boundaries and centre line of a crossing with edges [n, 3] and [m, 3] (module doc)."""
    edge1, edge2 = edge1.astype(np.float64), edge2.astype(np.float64)
    start, end = (edge1[0] + edge2[0]) / 2.0, (edge1[-1] + edge2[-1]) / 2.0
    probe = (edge1[0] + edge1[-1]) / 2.0
    side = (end[0] - start[0]) * (probe[1] - start[1]) - (end[1] - start[1]) * (probe[0] - start[0])
    left, right = (edge1, edge2) if side > 0 else (edge2, edge1)
    count = math.ceil(float(np.linalg.norm(end - start)) / CENTRE_SPACING_M) + 1
    return Crossing(start, end, left, right, midpoint_line(left, right, count))
