"""The token graphs of HPNet: who attends to whom, and what each edge says about the relation.

Tokens: a trajectory token per (agent n, step s) (row n·H + s), a lane token per lane, and a prediction token per
(agent, step, mode k) (row (n·H + s)·K + k). A prediction token lives at a pose: in the proposal stage the agent's
position and heading at step s (the same for every mode), in the refinement stage the midpoint of its proposal
and the proposal's direction there (one per mode). Every relation is the source's position in the destination's
frame (distance, bearing) and their heading difference, plus a step interval where time is involved. The official
code feeds both angles as numbers in [-π, π); here each is its cosine and sine, because an angle near ±π (a lane
point straight behind, oncoming traffic) jumps between the two ends under any rounding, so rotating the scene
changed the embeddings; cos/sin are continuous (one more input per angle to each relation MLP). With
`parity=official` (`official_relation`) the relation is the official one: distance, the raw bearing and the raw
heading difference, computed as the official code does (a float32 rotation-matrix product, atan2, the difference
wrapped to [-π, π)), so the official weights reproduce the official outputs bitwise.

Graphs:

- track → prediction: the agent's own trajectory tokens at steps s' with s - pos_duration <= s' <= s (interval
  s' - s; in the refinement stage s' - s - F//2, the anchor being F//2 steps ahead);
- lane → prediction: lanes within l2a_radius;
- agent: the other agents' predictions of the same step and mode within a2a_radius;
- history (historical prediction attention): the same agent's and mode's predictions made at the earlier steps
  s - pred_duration <= s' < s;
- mode: the other modes of the same agent and step (with a relation only in the refinement stage).

Every token reads steps <= its own only, so the prediction made at step s depends on inputs up to s (the window
rule, and the causality the no-leak tests check on the features). Tokens and sources at unobserved steps take part
in no edge. In the proposal stage a relation is the same for the K modes, so it is computed once and shared
(`attr_index`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from smartpretrain.train.backbones.layers.graph import radius, radius_graph, take


@dataclass
class Edges:
    """src[e] → dst[e]; `attr` [A, c] raw relation features, `attr_index` [E] its row per edge (None: one row each)."""

    src: torch.Tensor
    dst: torch.Tensor
    attr: torch.Tensor | None = None
    attr_index: torch.Tensor | None = None


# Features of `relation`: distance, bearing (cos, sin), heading difference (cos, sin).
RELATION_DIM = 5
# Features of `official_relation`: distance, bearing, heading difference (raw angles).
OFFICIAL_RELATION_DIM = 3
Relation = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def relation(src_xy: torch.Tensor, dst_xy: torch.Tensor, dst_heading: torch.Tensor,
             src_heading: torch.Tensor) -> torch.Tensor:
    """[E, RELATION_DIM]: distance, cos/sin of the bearing of the source in the destination's frame, cos/sin of
    their heading difference (a source at the destination's position has bearing 0)."""
    d = src_xy - dst_xy
    cos, sin = dst_heading.cos(), dst_heading.sin()
    x, y = cos * d[:, 0] + sin * d[:, 1], cos * d[:, 1] - sin * d[:, 0]
    length = torch.hypot(x, y)
    safe = length.clamp_min(1e-12)
    bearing_cos = torch.where(length > 0, x / safe, torch.ones_like(x))
    bearing_sin = torch.where(length > 0, y / safe, torch.zeros_like(y))
    delta = src_heading - dst_heading
    return torch.stack([length, bearing_cos, bearing_sin, delta.cos(), delta.sin()], dim=-1)


def official_relation(src_xy: torch.Tensor, dst_xy: torch.Tensor, dst_heading: torch.Tensor,
                      src_heading: torch.Tensor) -> torch.Tensor:
    """[E, OFFICIAL_RELATION_DIM]: the official relation (parity=official): distance, the bearing atan2 of
    R(-heading_dst)(p_src - p_dst) with R applied as a float32 matrix product, and the heading difference wrapped
    to [-π, π). Raw angles jump by 2π where rounding puts them on either side of ±π (module doc)."""
    cos, sin = dst_heading.cos(), dst_heading.sin()
    rotation = torch.stack([torch.stack([cos, sin], dim=-1), torch.stack([-sin, cos], dim=-1)], dim=-2)
    local = torch.matmul(rotation, (src_xy - dst_xy).unsqueeze(-1)).squeeze(-1)
    length = torch.norm(local, dim=-1)
    bearing = torch.atan2(local[..., 1], local[..., 0])
    delta = -math.pi + (src_heading - dst_heading + math.pi) % (2 * math.pi)
    return torch.stack([length, bearing, delta], dim=-1)


def relation_of(parity: str) -> tuple[Relation, int]:
    """The relation function and its width for a parity mode (train/backbones/parity.py)."""
    return (official_relation, OFFICIAL_RELATION_DIM) if parity == "official" else (relation, RELATION_DIM)


def step_pairs(steps: int, min_gap: int, max_gap: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(earlier s', later s) step pairs with min_gap <= s - s' <= max_gap."""
    s = torch.arange(steps, device=device)
    gap = s[None, :] - s[:, None]
    earlier, later = ((gap >= min_gap) & (gap <= max_gap)).nonzero(as_tuple=True)
    return earlier, later


def agent_step_pairs(valid: torch.Tensor, min_gap: int, max_gap: int) -> tuple[torch.Tensor, ...]:
    """Pairs of observed steps of the same agent: (src agent-step, dst agent-step, s' - s), rows n·H + s."""
    n, steps = valid.shape
    earlier, later = step_pairs(steps, min_gap, max_gap, valid.device)
    ok = valid[:, earlier] & valid[:, later]
    agent, pair = ok.nonzero(as_tuple=True)
    return agent * steps + earlier[pair], agent * steps + later[pair], (earlier[pair] - later[pair]).float()


def per_mode(edges: Edges, modes: int) -> Edges:
    """Agent-step edges → the same edge for each of the K modes (source and destination of the same mode),
    relations shared."""
    k = torch.arange(modes, device=edges.src.device)
    count = edges.src.shape[0]
    return Edges((edges.src[:, None] * modes + k).reshape(-1), (edges.dst[:, None] * modes + k).reshape(-1),
                 edges.attr, torch.arange(count, device=edges.src.device).repeat_interleave(modes))


def mode_pairs(token_valid: torch.Tensor, modes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(src, dst) token pairs of different modes of the same observed agent-step (`token_valid` [N·H])."""
    k = torch.arange(modes, device=token_valid.device)
    a, b = (k[:, None] != k[None, :]).nonzero(as_tuple=True)
    base = token_valid.nonzero(as_tuple=True)[0] * modes
    return (base[:, None] + a).reshape(-1), (base[:, None] + b).reshape(-1)


@dataclass
class Poses:
    """Positions [T, 2], headings [T], validity [T] and scene [T] of the destination tokens of a stage."""

    xy: torch.Tensor
    heading: torch.Tensor
    valid: torch.Tensor
    scene: torch.Tensor


def proposal_edges(positions: torch.Tensor, heading: torch.Tensor, valid: torch.Tensor, agent_batch: torch.Tensor,
                   num_scenes: int, lanes: Poses, modes: int, pos_duration: int, pred_duration: int,
                   a2a_radius: float, l2a_radius: float, relate: Relation = relation) -> dict[str, Edges]:
    """The proposal stage's graphs over prediction tokens posed at their agent-step (module doc)."""
    n, steps = valid.shape
    xy, yaw, ok = positions.reshape(-1, 2), heading.reshape(-1), valid.reshape(-1)
    scene = agent_batch.repeat_interleave(steps)

    src, dst, interval = agent_step_pairs(valid, 0, pos_duration)
    rel = relate(take(xy, src), take(xy, dst), take(yaw, dst), take(yaw, src))
    track = per_mode(Edges(src, dst, torch.cat([rel, interval[:, None]], dim=-1)), modes)
    track.src = src.repeat_interleave(modes)  # the source is the (mode-less) trajectory token

    src, dst = radius(lanes.xy, xy, l2a_radius, lanes.scene, scene, dst_mask=ok, num_groups=num_scenes)
    rel = relate(take(lanes.xy, src), take(xy, dst), take(yaw, dst), take(lanes.heading, src))
    lane = per_mode(Edges(src, dst, rel), modes)
    lane.src = src.repeat_interleave(modes)  # the source is the lane token

    step_of = torch.arange(steps, device=valid.device).repeat(n)
    src, dst = radius_graph(xy, a2a_radius, scene * steps + step_of, mask=ok, num_groups=num_scenes * steps)
    agent = per_mode(Edges(src, dst, relate(take(xy, src), take(xy, dst), take(yaw, dst), take(yaw, src))), modes)

    src, dst, interval = agent_step_pairs(valid, 1, pred_duration)
    rel = relate(take(xy, src), take(xy, dst), take(yaw, dst), take(yaw, src))
    history = per_mode(Edges(src, dst, torch.cat([rel, interval[:, None]], dim=-1)), modes)

    mode = Edges(*mode_pairs(ok, modes))
    return {"track": track, "lane": lane, "agent": agent, "history": history, "mode": mode}


def refinement_edges(positions: torch.Tensor, heading: torch.Tensor, valid: torch.Tensor, agent_batch: torch.Tensor,
                     num_scenes: int, lanes: Poses, anchor_xy: torch.Tensor, anchor_heading: torch.Tensor,
                     anchor_offset: int, pos_duration: int, pred_duration: int, a2a_radius: float,
                     l2a_radius: float, relate: Relation = relation) -> dict[str, Edges]:
    """The refinement stage's graphs over prediction tokens posed at their anchors `anchor_xy` [N, H, K, 2] /
    `anchor_heading` [N, H, K] (every relation per mode)."""
    n, steps, modes = anchor_heading.shape
    xy, yaw, ok = positions.reshape(-1, 2), heading.reshape(-1), valid.reshape(-1)
    token_xy, token_yaw = anchor_xy.reshape(-1, 2), anchor_heading.reshape(-1)
    token_ok = ok.repeat_interleave(modes)
    k = torch.arange(modes, device=valid.device)

    src, dst, interval = agent_step_pairs(valid, 0, pos_duration)
    src, dst_token = src.repeat_interleave(modes), (dst[:, None] * modes + k).reshape(-1)
    rel = relate(take(xy, src), take(token_xy, dst_token), take(token_yaw, dst_token), take(yaw, src))
    interval = interval.repeat_interleave(modes) - anchor_offset
    track = Edges(src, dst_token, torch.cat([rel, interval[:, None]], dim=-1))

    token_scene = agent_batch.repeat_interleave(steps * modes)
    src, dst = radius(lanes.xy, token_xy, l2a_radius, lanes.scene, token_scene, dst_mask=token_ok,
                      num_groups=num_scenes)
    lane = Edges(src, dst, relate(take(lanes.xy, src), take(token_xy, dst), take(token_yaw, dst),
                                    take(lanes.heading, src)))

    group = (agent_batch[:, None, None] * steps + torch.arange(steps, device=valid.device)[None, :, None]) * modes
    group = (group + k).reshape(-1)
    src, dst = radius_graph(token_xy, a2a_radius, group, mask=token_ok, num_groups=num_scenes * steps * modes)
    agent = Edges(src, dst, relate(take(token_xy, src), take(token_xy, dst), take(token_yaw, dst),
                                     take(token_yaw, src)))

    src, dst, interval = agent_step_pairs(valid, 1, pred_duration)
    src, dst = (src[:, None] * modes + k).reshape(-1), (dst[:, None] * modes + k).reshape(-1)
    rel = relate(take(token_xy, src), take(token_xy, dst), take(token_yaw, dst), take(token_yaw, src))
    history = Edges(src, dst, torch.cat([rel, interval.repeat_interleave(modes)[:, None]], dim=-1))

    src, dst = mode_pairs(ok, modes)
    mode = Edges(src, dst, relate(take(token_xy, src), take(token_xy, dst), take(token_yaw, dst),
                                    take(token_yaw, src)))
    return {"track": track, "lane": lane, "agent": agent, "history": history, "mode": mode}
