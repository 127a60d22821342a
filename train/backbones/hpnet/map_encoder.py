"""HPNet's map encoder: each lane reads its centreline segments, then the lanes read each other over the lane graph.

Lane tokens start from the lane's own attributes (length, intersection, turn direction, traffic control), segment
tokens from their length; a segment's relation to its lane and a lane's relation to another are the source's
position in the destination's frame and their heading difference (edges.relation), lane-lane relations also the
hop count and the edge type (adjacent / predecessor / successor, one-hot). Everything is relative, so the lane
embeddings do not change when the scene is rotated or shifted (under `parity=official` only up to the official raw
angles' 2π jumps near ±π: edges.py).
"""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.hpnet.attention import GraphAttention
from smartpretrain.train.backbones.hpnet.edges import relation_of
from smartpretrain.train.backbones.hpnet.features import HPNetBatch
from smartpretrain.train.backbones.hpnet.mlp import TwoLayerMLP
from smartpretrain.train.backbones.layers.graph import take
from torch import nn
from torch.nn import functional as F

NUM_LANE_EDGE_TYPES = 3


class MapEncoder(nn.Module):
    """Lanes of a batch → embeddings [L, D]."""

    def __init__(self, dim: int, num_heads: int, dropout: float, parity: str = "project") -> None:
        super().__init__()
        self.relate, relation_dim = relation_of(parity)
        self.segment_embed = TwoLayerMLP(1, dim, dim)
        self.lane_embed = TwoLayerMLP(4, dim, dim)
        self.segment_edge_embed = TwoLayerMLP(relation_dim, dim, dim)
        self.lane_edge_embed = TwoLayerMLP(relation_dim + 1 + NUM_LANE_EDGE_TYPES, dim, dim)  # + hop, type
        self.segment_attn = GraphAttention(dim, num_heads, dropout, has_edge_attr=True, self_attention=False)
        self.lane_attn = GraphAttention(dim, num_heads, dropout, has_edge_attr=True, self_attention=True)

    def forward(self, batch: HPNetBatch) -> torch.Tensor:
        segments = self.segment_embed(batch.segment_length.unsqueeze(-1))
        lanes = self.lane_embed(batch.lane_attributes)
        owner = batch.segment_lane
        seg_rel = self.relate(batch.segment_position, take(batch.lane_position, owner), take(batch.lane_heading, owner),
                           batch.segment_heading)
        src = torch.arange(owner.shape[0], device=owner.device)
        lanes = self.segment_attn(segments, lanes, src, owner, self.segment_edge_embed(seg_rel))
        a, b = batch.lane_edge_index
        lane_rel = self.relate(take(batch.lane_position, a), take(batch.lane_position, b), take(batch.lane_heading, b),
                            take(batch.lane_heading, a))
        kind = F.one_hot(batch.lane_edge_type, NUM_LANE_EDGE_TYPES).to(lane_rel.dtype)
        attr = torch.cat([lane_rel, batch.lane_edge_hop.unsqueeze(-1), kind], dim=-1)
        return self.lane_attn(lanes, None, a, b, self.lane_edge_embed(attr))
