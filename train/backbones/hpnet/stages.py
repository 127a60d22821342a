"""The two stages of HPNet's decoder, each: context attention, then L rounds of triple factorised attention.

Context: every prediction token reads its agent's trajectory tokens and the nearby lanes (two cross-attentions of
the same tokens, summed, as the official). Triple factorised attention, per round: agents of the same step and mode
(social), the same agent's and mode's predictions at earlier steps (historical prediction attention), the other
modes of the same agent and step. Graphs and their relations come from edges.py; the relation embeddings are
shared by both stages and passed in.
"""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.hpnet.attention import GraphAttention
from smartpretrain.train.backbones.hpnet.edges import Edges
from torch import nn


class ContextAttention(nn.Module):
    """Trajectory → prediction and lane → prediction cross-attention, summed."""

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.track_attn = GraphAttention(dim, num_heads, dropout, has_edge_attr=True, self_attention=False)
        self.lane_attn = GraphAttention(dim, num_heads, dropout, has_edge_attr=True, self_attention=False)

    def forward(self, tokens: torch.Tensor, tracks: torch.Tensor, lanes: torch.Tensor, track: Edges,
                track_attr: torch.Tensor, lane: Edges, lane_attr: torch.Tensor) -> torch.Tensor:
        from_track = self.track_attn(tracks, tokens, track.src, track.dst, track_attr, track.attr_index)
        from_lanes = self.lane_attn(lanes, tokens, lane.src, lane.dst, lane_attr, lane.attr_index)
        return from_track + from_lanes


class TripleAttention(nn.Module):
    """L rounds of agent, history and mode self-attention over prediction tokens."""

    def __init__(self, dim: int, num_heads: int, dropout: float, num_layers: int, mode_relation: bool) -> None:
        super().__init__()
        self.agent_layers = nn.ModuleList(GraphAttention(dim, num_heads, dropout, True, True)
                                          for _ in range(num_layers))
        self.history_layers = nn.ModuleList(GraphAttention(dim, num_heads, dropout, True, True)
                                            for _ in range(num_layers))
        self.mode_layers = nn.ModuleList(GraphAttention(dim, num_heads, dropout, mode_relation, True)
                                         for _ in range(num_layers))

    def forward(self, tokens: torch.Tensor, agent: Edges, agent_attr: torch.Tensor, history: Edges,
                history_attr: torch.Tensor, mode: Edges, mode_attr: torch.Tensor | None) -> torch.Tensor:
        for agent_layer, history_layer, mode_layer in zip(self.agent_layers, self.history_layers, self.mode_layers):
            tokens = agent_layer(tokens, None, agent.src, agent.dst, agent_attr, agent.attr_index)
            tokens = history_layer(tokens, None, history.src, history.dst, history_attr, history.attr_index)
            tokens = mode_layer(tokens, None, mode.src, mode.dst, mode_attr, mode.attr_index)
        return tokens
