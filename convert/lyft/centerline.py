"""A Lyft lane's centreline from its two boundaries (the map stores only the boundaries).

The centre at arc fraction s is the midpoint of the left and the right boundary at the same fraction of their own
lengths (l5kit's MapAPI pairs them the same way, at a fixed number of points). Both boundaries are linear between
their vertices, so the midpoint curve is linear between the union of both boundaries' vertex fractions: sampling it
there gives that curve exactly, at any spacing the map builder then resamples it to.
"""

from __future__ import annotations

import numpy as np


def arc_fractions(points: np.ndarray) -> np.ndarray:
    """Each vertex's share of the polyline's length, 0..1 (evenly spread where the polyline has no length)."""
    if len(points) < 2:
        return np.zeros(len(points))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, len(points))


def at_fractions(points: np.ndarray, fractions: np.ndarray, where: np.ndarray) -> np.ndarray:
    """The polyline (vertices at `fractions`) at the fractions `where` [k] -> [k, 3]."""
    if len(points) == 1:
        return np.repeat(points, len(where), axis=0)
    return np.stack([np.interp(where, fractions, points[:, d]) for d in range(points.shape[1])], axis=1)


def midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The centreline [n, 3] between two boundaries [k, 3] (module doc)."""
    fl, fr = arc_fractions(left), arc_fractions(right)
    union = np.unique(np.concatenate([fl, fr]))
    return 0.5 * (at_fractions(left, fl, union) + at_fractions(right, fr, union))
