"""QCNet's scene encoder: map polygons from their points and from each other, then every agent at every history step
from its own past (temporal attention), the map around it and the agents around it at that step.

Graphs (edge j → i, built here from the batch in plain torch, ../layers/graph.py):
- point → polygon: each point to the polygon it belongs to.
- polygon → polygon: every pair closer than `pl2pl_radius` (relation 0) merged with the typed lane relations of
  polygons.py (the typed edge wins where both exist, as the official max-merge).
- temporal: agent step s → step t of the same agent, both valid, 0 < t − s <= `time_span` (the past only).
- polygon → agent step: polygons within `pl2a_radius` of the agent's position at that step.
- agent → agent at the same step: both valid, closer than `a2a_radius`.
Agent steps are rows n·H + t of the [N·H, D] state, agent-major throughout (no transposes between blocks).
`parity` (../parity.py): "official" sizes the type embeddings by the official vocabularies (vocabulary.py),
embeds angles as raw values without the ±π snap and takes angles with the official atan2 (no 1 mm guard).
"""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.layers.graph import radius, radius_graph
from smartpretrain.train.backbones.parity import DEFAULT_PARITY
from smartpretrain.train.backbones.qcnet.features import QCNetBatch
from smartpretrain.train.backbones.qcnet.layers import AttentionLayer, FourierEmbedding
from smartpretrain.train.backbones.qcnet.polygons import NUM_POLYGON_TYPES, NUM_RELATIONS, NUM_SIDES
from smartpretrain.train.backbones.qcnet.relative import (
    AGENT_FEATURE_ANGLES,
    ANGLE_COLUMNS,
    angle_between,
    relative_encoding,
)
from smartpretrain.train.backbones.qcnet.vocabulary import vocabulary
from torch import nn


def _merge_typed(radius_edges: torch.Tensor, typed_edges: torch.Tensor, typed: torch.Tensor,
                 num_nodes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Union of untyped radius edges and typed edges; a pair in both keeps the largest type."""
    edges = torch.cat([radius_edges, typed_edges], dim=1)
    types = torch.cat([typed.new_zeros(radius_edges.shape[1]), typed])
    key = edges[0] * num_nodes + edges[1]
    unique, inverse = torch.unique(key, return_inverse=True)
    best = types.new_zeros(unique.shape[0]).scatter_reduce(0, inverse, types, "amax", include_self=True)
    return torch.stack([unique // num_nodes, unique % num_nodes]), best


class MapEncoder(nn.Module):
    """Polygon embeddings [L, D] from point → polygon and polygon → polygon attention."""

    def __init__(self, dim: int, num_heads: int, head_dim: int, num_bands: int, num_layers: int, dropout: float,
                 pl2pl_radius: float, periodic_angles: bool = True, parity: str = DEFAULT_PARITY) -> None:
        super().__init__()
        self.pl2pl_radius = pl2pl_radius
        self.guarded = parity != "official"
        codes = vocabulary(parity)
        self.type_pt_emb = nn.Embedding(codes.num_point_types, dim)
        self.side_pt_emb = nn.Embedding(NUM_SIDES, dim)
        self.type_pl_emb = nn.Embedding(NUM_POLYGON_TYPES, dim)
        self.int_pl_emb = nn.Embedding(codes.num_intersection, dim)
        self.type_pl2pl_emb = nn.Embedding(NUM_RELATIONS, dim)
        self.x_pt_emb = FourierEmbedding(1, dim, num_bands)
        self.x_pl_emb = FourierEmbedding(0, dim, num_bands)
        self.r_pt2pl_emb = FourierEmbedding(3, dim, num_bands, ANGLE_COLUMNS, periodic_angles, self.guarded)
        self.r_pl2pl_emb = FourierEmbedding(3, dim, num_bands, ANGLE_COLUMNS, periodic_angles, self.guarded)
        self.pt2pl_layers = nn.ModuleList(
            AttentionLayer(dim, num_heads, head_dim, dropout, bipartite=True, has_pos_emb=True)
            for _ in range(num_layers))
        self.pl2pl_layers = nn.ModuleList(
            AttentionLayer(dim, num_heads, head_dim, dropout, bipartite=False, has_pos_emb=True)
            for _ in range(num_layers))

    def forward(self, batch: QCNetBatch) -> torch.Tensor:
        num_pl = batch.pl_position.shape[0]
        x_pt = self.x_pt_emb(batch.pt_magnitude.unsqueeze(-1),
                             [self.type_pt_emb(batch.pt_type), self.side_pt_emb(batch.pt_side)])
        x_pl = self.x_pl_emb(None, [self.type_pl_emb(batch.pl_type), self.int_pl_emb(batch.pl_intersection)])
        points = torch.arange(batch.pt_polygon.shape[0], device=x_pt.device)
        edge_pt2pl = torch.stack([points, batch.pt_polygon])
        r_pt2pl = self.r_pt2pl_emb(relative_encoding(batch.pt_position, batch.pt_orientation, batch.pl_position,
                                                     batch.pl_orientation, edge_pt2pl, guarded=self.guarded))
        near = radius_graph(batch.pl_position, self.pl2pl_radius, batch.pl_batch, num_groups=batch.num_scenes)
        edge_pl2pl, relation = _merge_typed(near, batch.pl_edge_index, batch.pl_edge_type, num_pl)
        r_pl2pl = self.r_pl2pl_emb(relative_encoding(batch.pl_position, batch.pl_orientation, batch.pl_position,
                                                     batch.pl_orientation, edge_pl2pl, guarded=self.guarded),
                                   [self.type_pl2pl_emb(relation)])
        for pt2pl, pl2pl in zip(self.pt2pl_layers, self.pl2pl_layers):
            x_pl = pt2pl((x_pt, x_pl), r_pt2pl, edge_pt2pl)
            x_pl = pl2pl(x_pl, r_pl2pl, edge_pl2pl)
        return x_pl


class AgentEncoder(nn.Module):
    """Per-step agent embeddings [N, H, D] from temporal, map → agent and agent → agent attention."""

    def __init__(self, dim: int, num_heads: int, head_dim: int, num_bands: int, num_layers: int, dropout: float,
                 time_span: int, pl2a_radius: float, a2a_radius: float, periodic_angles: bool = True,
                 parity: str = DEFAULT_PARITY) -> None:
        super().__init__()
        self.dim, self.time_span = dim, time_span
        self.pl2a_radius, self.a2a_radius = pl2a_radius, a2a_radius
        self.guarded = parity != "official"
        self.type_a_emb = nn.Embedding(vocabulary(parity).num_agent_types, dim)
        snap = self.guarded
        self.x_a_emb = FourierEmbedding(4, dim, num_bands, AGENT_FEATURE_ANGLES, periodic_angles, snap)
        self.r_t_emb = FourierEmbedding(4, dim, num_bands, ANGLE_COLUMNS, periodic_angles, snap)
        self.r_pl2a_emb = FourierEmbedding(3, dim, num_bands, ANGLE_COLUMNS, periodic_angles, snap)
        self.r_a2a_emb = FourierEmbedding(3, dim, num_bands, ANGLE_COLUMNS, periodic_angles, snap)
        self.t_attn_layers = nn.ModuleList(
            AttentionLayer(dim, num_heads, head_dim, dropout, bipartite=False, has_pos_emb=True)
            for _ in range(num_layers))
        self.pl2a_attn_layers = nn.ModuleList(
            AttentionLayer(dim, num_heads, head_dim, dropout, bipartite=True, has_pos_emb=True)
            for _ in range(num_layers))
        self.a2a_attn_layers = nn.ModuleList(
            AttentionLayer(dim, num_heads, head_dim, dropout, bipartite=False, has_pos_emb=True)
            for _ in range(num_layers))

    def temporal_edges(self, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Edges (n·H + s → n·H + t) with 0 < t − s <= time span, both steps valid; and t − s per edge."""
        n, h = mask.shape
        ids = torch.arange(n * h, device=mask.device).view(n, h)
        src, dst, gap = [], [], []
        for k in range(1, min(self.time_span, h - 1) + 1):
            both = mask[:, :-k] & mask[:, k:]
            src.append(ids[:, :-k][both])
            dst.append(ids[:, k:][both])
            gap.append(torch.full_like(src[-1], k))
        if not src:
            empty = torch.zeros(0, dtype=torch.long, device=mask.device)
            return torch.stack([empty, empty]), empty
        return torch.stack([torch.cat(src), torch.cat(dst)]), torch.cat(gap)

    def forward(self, batch: QCNetBatch, x_pl: torch.Tensor) -> torch.Tensor:
        n, h = batch.step_valid.shape
        mask = batch.step_valid.reshape(-1)
        pos = batch.positions.reshape(-1, 2)
        head = batch.headings.reshape(-1)
        motion = torch.cat([batch.positions.new_zeros(n, 1, 2), batch.positions[:, 1:] - batch.positions[:, :-1]],
                           dim=1).reshape(-1, 2)
        # Only a valid step has a motion vector (both ends observed); elsewhere it would be an absolute position.
        motion = motion * mask.unsqueeze(-1)
        vel = batch.velocities.reshape(-1, 2)
        features = torch.stack([motion.norm(dim=-1), angle_between(head, motion, self.guarded), vel.norm(dim=-1),
                                angle_between(head, vel, self.guarded)], dim=-1)
        x_a = self.x_a_emb(features, [self.type_a_emb(batch.agent_type).repeat_interleave(h, dim=0)])

        edge_t, gap = self.temporal_edges(batch.step_valid)
        r_t = self.r_t_emb(relative_encoding(pos, head, pos, head, edge_t, time_delta=-gap, guarded=self.guarded))

        step_group = batch.agent_batch.repeat_interleave(h)
        edge_pl2a = radius(batch.pl_position, pos, self.pl2a_radius, batch.pl_batch, step_group, dst_mask=mask,
                           num_groups=batch.num_scenes)
        r_pl2a = self.r_pl2a_emb(relative_encoding(batch.pl_position, batch.pl_orientation, pos, head, edge_pl2a,
                                                   guarded=self.guarded))
        # agent → agent at the same step: one group per (scene, step)
        same_step = step_group * h + torch.arange(h, device=pos.device).repeat(n)
        edge_a2a = radius_graph(pos, self.a2a_radius, same_step, mask=mask, num_groups=batch.num_scenes * h)
        r_a2a = self.r_a2a_emb(relative_encoding(pos, head, pos, head, edge_a2a, guarded=self.guarded))

        for t_attn, pl2a, a2a in zip(self.t_attn_layers, self.pl2a_attn_layers, self.a2a_attn_layers):
            x_a = t_attn(x_a, r_t, edge_t)
            x_a = pl2a((x_pl, x_a), r_pl2a, edge_pl2a)
            x_a = a2a(x_a, r_a2a, edge_a2a)
        return x_a.view(n, h, self.dim)

