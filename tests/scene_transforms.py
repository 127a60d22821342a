"""A whole scene rotated and shifted, for the SE(2)-invariance tests of the backbones (one definition for all)."""

from __future__ import annotations

import math

import numpy as np
from smartpretrain.schema import Scenario


def transformed(scenario: Scenario, angle: float, shift: tuple[float, float]) -> Scenario:
    """The whole scene rotated by `angle` about the origin, then shifted. Positions stay float64 (the float32
    originals are exact in float64), so that the two scenes differ by the transform only; headings turn where they
    are valid, velocities where the agent is observed."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    position = scenario.position.astype(np.float64)
    position[..., :2] = position[..., :2] @ rot.T + np.asarray(shift)
    position[~scenario.valid] = 0.0
    heading = np.where(scenario.heading_valid, (scenario.heading + angle + np.pi) % (2 * np.pi) - np.pi, 0.0)
    velocity = np.where(scenario.valid[..., None], scenario.velocity @ rot.T, 0.0)
    points = scenario.map_points.astype(np.float64)
    points[:, :2] = points[:, :2] @ rot.T + np.asarray(shift)
    return scenario.replace(position=position, heading=heading, velocity=velocity, map_points=points)
