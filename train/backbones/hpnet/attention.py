"""HPNet's attention block over graph edges, in plain torch (the official one is a torch-geometric MessagePassing).

Pre-norm multi-head attention of destination tokens over their incoming edges, keys and values from the source
token plus (optionally) an edge embedding, then a pre-norm feed-forward; both residual. As in the official block
the attention residual is added to the *normalised* destination (x ← norm(x) + attention), there is no output
projection, and a token without edges keeps norm(x) + FFN.

Edge embeddings can be shared by several edges (`attr_index`): the proposal stage of HPNet has the same relation
for every mode of a token, so its edge embeddings are computed once per (token, relation) and gathered for the K
modes instead of being recomputed K times.
"""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.layers.graph import scatter_sum, segment_softmax, take
from torch import nn


class GraphAttention(nn.Module):
    """One attention block; `self_attention` shares the source and destination norm (one token set)."""

    def __init__(self, dim: int, num_heads: int, dropout: float, has_edge_attr: bool, self_attention: bool) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"embed dim {dim} is not divisible by {num_heads} heads")
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.has_edge_attr, self.self_attention = has_edge_attr, self_attention
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        if has_edge_attr:
            self.edge_k = nn.Linear(dim, dim)
            self.edge_v = nn.Linear(dim, dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(4 * dim, dim))
        self.attn_drop = nn.Dropout(dropout)
        self.norm_src = nn.LayerNorm(dim)
        if not self_attention:
            self.norm_dst = nn.LayerNorm(dim)
        if has_edge_attr:
            self.norm_edge = nn.LayerNorm(dim)
        self.norm_ffn = nn.LayerNorm(dim)

    def forward(self, x_src: torch.Tensor, x_dst: torch.Tensor | None, src: torch.Tensor, dst: torch.Tensor,
                edge_attr: torch.Tensor | None = None, attr_index: torch.Tensor | None = None) -> torch.Tensor:
        """Updated destination tokens [Nd, D]. `x_dst` None for self-attention (x_src is both); edges (src[e] →
        dst[e]); `edge_attr` [A, D] with `attr_index` [E] (None: one row per edge)."""
        if self.self_attention:
            if x_dst is not None:
                raise ValueError("self-attention takes one token set")
            source = target = self.norm_src(x_src)
        else:
            if x_dst is None:
                raise ValueError("cross-attention needs destination tokens")
            source, target = self.norm_src(x_src), self.norm_dst(x_dst)
        shape = (-1, self.num_heads, self.head_dim)
        query = take(self.q(target), dst).view(shape)
        key = take(self.k(source), src).view(shape)
        value = take(self.v(source), src).view(shape)
        if self.has_edge_attr:
            if edge_attr is None:
                raise ValueError("this attention block needs edge attributes")
            edge = self.norm_edge(edge_attr)
            edge_key, edge_value = self.edge_k(edge), self.edge_v(edge)
            if attr_index is not None:
                edge_key, edge_value = take(edge_key, attr_index), take(edge_value, attr_index)
            key = key + edge_key.view(shape)
            value = value + edge_value.view(shape)
        weight = (query * key).sum(-1) / self.head_dim ** 0.5
        weight = self.attn_drop(segment_softmax(weight, dst, target.shape[0]))
        message = scatter_sum((value * weight.unsqueeze(-1)).reshape(-1, self.num_heads * self.head_dim), dst,
                              target.shape[0])
        out = target + message
        return out + self.ffn(self.norm_ffn(out))
