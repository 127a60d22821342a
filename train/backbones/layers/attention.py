"""Attention of nodes over their incoming graph edges (the radius graphs of graph.py), with a gated update."""

from __future__ import annotations

import math

import torch
from smartpretrain.train.backbones.layers.graph import scatter_sum, segment_softmax
from smartpretrain.train.backbones.layers.mlp import feed_forward
from torch import nn


class GatedGraphAttention(nn.Module):
    """Multi-head attention of destination nodes over their incoming edges, then HiVT's gated update.

    The update mixes the attention result m with a projection of the node itself: m + g·(W_self·x − m), with
    the gate g = σ(W_ih·m + W_hh·x); a node without edges gets g·W_self·x (m = 0), as in the official code.
    Subclasses build the keys and values; this class owns queries, softmax, gate and output projection.
    """

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed dim {dim} is not divisible by {num_heads} heads")
        self.dim, self.num_heads = dim, num_heads
        self.lin_self = nn.Linear(dim, dim)
        self.lin_ih = nn.Linear(dim, dim)
        self.lin_hh = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)
        self.attn_drop = nn.Dropout(dropout)
        self.proj_drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = feed_forward(dim, dropout)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.view(-1, self.num_heads, self.dim // self.num_heads)

    def attend(self, centre: torch.Tensor, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
               dst: torch.Tensor) -> torch.Tensor:
        """Gated attention output for every node of `centre` [N, D]; query/key/value per edge [E, D]."""
        q, k, v = self._heads(query), self._heads(key), self._heads(value)
        alpha = (q * k).sum(-1) / math.sqrt(self.dim // self.num_heads)
        alpha = self.attn_drop(segment_softmax(alpha, dst, centre.shape[0]))
        message = scatter_sum((v * alpha.unsqueeze(-1)).reshape(-1, self.dim), dst, centre.shape[0])
        gate = torch.sigmoid(self.lin_ih(message) + self.lin_hh(centre))
        out = message + gate * (self.lin_self(centre) - message)
        return self.proj_drop(self.out_proj(out))
