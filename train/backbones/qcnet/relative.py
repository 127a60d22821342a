"""QCNet's relative positional encodings of an edge j → i: distance, the direction of j seen from i's heading,
j's orientation relative to i's (and the time difference for temporal edges). Only differences of positions and
of angles enter, so every encoding is unchanged when the whole scene is rotated and shifted. Columns that are
angles are listed in ANGLE_COLUMNS (the Fourier embeddings treat them as periodic, layers.py)."""

from __future__ import annotations

import math

import torch
from smartpretrain.train.backbones.layers.graph import take


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angles to [-π, π)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


# Vectors shorter than this have no direction (a polygon's own first point seen from the polygon, a parked car's
# float-rounding motion): their angle is 0 rather than whatever rounding makes of it.
MIN_VECTOR_NORM = 1e-3


# Which columns of each encoding (and of the agent step features) are angles.
ANGLE_COLUMNS = (1, 2)
AGENT_FEATURE_ANGLES = (1, 3)


def angle_between(heading: torch.Tensor, vectors: torch.Tensor, guarded: bool = True) -> torch.Tensor:
    """Signed angle from the direction `heading` [E] to `vectors` [E, 2], in [-π, π); 0 for vectors shorter
    than MIN_VECTOR_NORM. `guarded=False` (parity=official): the official angle, atan2(c × v, c · v) with
    c = (cos, sin) of the heading, in (-π, π], whatever rounding makes of a near-zero vector."""
    cos, sin = heading.cos(), heading.sin()
    cross = cos * vectors[:, 1] - sin * vectors[:, 0]
    if not guarded:  # the official expression: its sum decides the sign of a zero dot product, so atan2(0, ±0)
        return torch.atan2(cross, (torch.stack([cos, sin], dim=-1) * vectors).sum(dim=-1))
    angle = wrap_angle(torch.atan2(cross, cos * vectors[:, 0] + sin * vectors[:, 1]))
    return torch.where(vectors.norm(dim=-1) < MIN_VECTOR_NORM, torch.zeros_like(angle), angle)


def relative_encoding(src_pos: torch.Tensor, src_heading: torch.Tensor, dst_pos: torch.Tensor,
                      dst_heading: torch.Tensor, edge_index: torch.Tensor,
                      time_delta: torch.Tensor | None = None, guarded: bool = True) -> torch.Tensor:
    """[E, 3] (or [E, 4] with `time_delta` [E]): ‖p_j − p_i‖, angle of p_j − p_i from θ_i, wrap(θ_j − θ_i);
    `guarded`: as `angle_between`'s."""
    j, i = edge_index[0], edge_index[1]
    rel = take(src_pos, j) - take(dst_pos, i)
    theta_i = take(dst_heading, i)
    parts = [rel.norm(dim=-1), angle_between(theta_i, rel, guarded), wrap_angle(take(src_heading, j) - theta_i)]
    if time_delta is not None:
        parts.append(time_delta.to(rel.dtype))
    return torch.stack(parts, dim=-1)
