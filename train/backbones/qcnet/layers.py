"""QCNet's building blocks: the Fourier embedding of continuous inputs, the attention layer over graph edges with
relative positional encodings, and the two-layer output MLP (layer shapes as the official modules)."""

from __future__ import annotations

import math

import torch
from smartpretrain.train.backbones.layers.graph import scatter_sum, segment_softmax, take
from torch import nn

# Angles within this of ±π are read as -π when angles are embedded as plain numbers (periodic_angles=False under
# parity=project): π and -π, the same direction, embed far apart there, exactly opposite directions are common (a
# crossing's two walking directions) and rounding would put them on either side. parity=official does not snap.
ANGLE_SNAP = 1e-4


class FourierEmbedding(nn.Module):
    """Continuous inputs [n, c] (+ categorical embeddings) → [n, D].

    Each input x_i goes through learnt frequencies f_i [bands]: [cos 2πf_i x_i, sin 2πf_i x_i, x_i] → its own MLP;
    the per-input embeddings and the categorical ones are summed, then LayerNorm, ReLU, Linear (the official
    embedding). With no continuous input (c = 0) only the categorical embeddings are summed.

    `angles`: the inputs that are angles. With `periodic_angles` (the default) they get the circle's own Fourier
    basis instead, [cos kθ, sin kθ for k = 1..bands, 0], which is continuous where θ wraps from π to -π; the
    official features of a raw angle jump there, so a direction straight behind an agent (θ ≈ ±π: every past
    position of an agent driving straight, seen from its heading) embeds one of two far-apart ways depending on
    float rounding, and the model's output depends on how the scene is rotated. The MLP shapes are the same either
    way; learnt frequencies exist only for the inputs that use them. Without `periodic_angles`, angles within
    ANGLE_SNAP of ±π are read as -π unless `snap_angles` is off (the official embedding: the raw value).
    """

    def __init__(self, input_dim: int, dim: int, num_bands: int, angles: tuple[int, ...] = (),
                 periodic_angles: bool = True, snap_angles: bool = True) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.periodic = tuple(i for i in angles if periodic_angles)
        self.snapped = tuple(i for i in angles if not periodic_angles and snap_angles)
        self.learnt = tuple(i for i in range(input_dim) if i not in self.periodic)
        self.freqs = nn.Embedding(len(self.learnt), num_bands) if self.learnt else None
        if self.periodic:
            self.register_buffer("harmonics", torch.arange(1, num_bands + 1, dtype=torch.float32), persistent=False)
        self.mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(2 * num_bands + 1, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                          nn.Linear(dim, dim))
            for _ in range(input_dim))
        self.to_out = nn.Sequential(nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))

    def _features(self, continuous: torch.Tensor) -> list[torch.Tensor]:
        """[cos, sin, value] features [n, 2·bands + 1] of each input."""
        out: list[torch.Tensor] = [continuous.new_empty(0)] * self.input_dim
        if self.learnt:
            assert self.freqs is not None
            values = continuous[:, list(self.learnt)]  # a copy (advanced indexing)
            for i in self.snapped:
                theta = values[:, self.learnt.index(i)]
                values[:, self.learnt.index(i)] = torch.where(theta.abs() > math.pi - ANGLE_SNAP,
                                                              torch.full_like(theta, -math.pi), theta)
            phase = values.unsqueeze(-1) * self.freqs.weight * (2 * math.pi)  # [n, c', bands]
            features = torch.cat([phase.cos(), phase.sin(), values.unsqueeze(-1)], dim=-1)
            # unbind, not features[:, i]: its backward is one stack, not a zero-filled [n, c, ·] tensor per input
            for i, f in zip(self.learnt, features.unbind(1)):
                out[i] = f
        if self.periodic:
            theta = continuous[:, list(self.periodic)].unsqueeze(-1) * self.harmonics  # [n, c'', bands]
            features = torch.cat([theta.cos(), theta.sin(), theta.new_zeros(*theta.shape[:2], 1)], dim=-1)
            for i, f in zip(self.periodic, features.unbind(1)):
                out[i] = f
        return out

    def forward(self, continuous: torch.Tensor | None,
                categorical: list[torch.Tensor] | None = None) -> torch.Tensor:
        if continuous is None or not self.input_dim:
            if not categorical:
                raise ValueError("a Fourier embedding needs continuous or categorical inputs")
            out = torch.stack(categorical).sum(dim=0)
        else:
            out = sum(mlp(x) for x, mlp in zip(self._features(continuous), self.mlps))
            if categorical:
                out = out + torch.stack(categorical).sum(dim=0)
        return self.to_out(out)


class AttentionLayer(nn.Module):
    """Pre-norm multi-head attention of destination nodes over incoming edges, then a pre-norm feed-forward.

    Keys and values of an edge j → i are the source's plus a projection of the edge's relative encoding r_ji;
    the aggregate m is mixed with the destination by a gate, m + g·(W_s·x_i − m) with g = σ(W_g·[m, x_i]); each
    block's output is LayerNormed and added to its input. `bipartite`: source and destination are different node
    sets with their own pre-norms. A destination without edges gets only the gated self term.
    """

    def __init__(self, dim: int, num_heads: int, head_dim: int, dropout: float, *, bipartite: bool,
                 has_pos_emb: bool) -> None:
        super().__init__()
        inner = num_heads * head_dim
        self.num_heads, self.head_dim, self.has_pos_emb = num_heads, head_dim, has_pos_emb
        self.to_q = nn.Linear(dim, inner)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v = nn.Linear(dim, inner)
        if has_pos_emb:
            self.to_k_r = nn.Linear(dim, inner, bias=False)
            self.to_v_r = nn.Linear(dim, inner)
            self.attn_prenorm_r = nn.LayerNorm(dim)
        self.to_s = nn.Linear(dim, inner)
        self.to_g = nn.Linear(inner + dim, inner)
        self.to_out = nn.Linear(inner, dim)
        self.attn_drop = nn.Dropout(dropout)
        self.ff_mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                    nn.Linear(4 * dim, dim))
        self.attn_prenorm_x_src = nn.LayerNorm(dim)
        self.attn_prenorm_x_dst = nn.LayerNorm(dim) if bipartite else self.attn_prenorm_x_src
        self.attn_postnorm = nn.LayerNorm(dim)
        self.ff_prenorm = nn.LayerNorm(dim)
        self.ff_postnorm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor | tuple[torch.Tensor, torch.Tensor], r: torch.Tensor | None,
                edge_index: torch.Tensor) -> torch.Tensor:
        """`x`: nodes [n, D] (or (sources, destinations)); `r`: per-edge encodings [E, D]; `edge_index` [2, E]
        (source, destination). Returns the destinations' new states."""
        if isinstance(x, torch.Tensor):
            x_dst = x
            src = dst = self.attn_prenorm_x_src(x)
        else:
            x_dst = x[1]
            src, dst = self.attn_prenorm_x_src(x[0]), self.attn_prenorm_x_dst(x[1])
        shape = (-1, self.num_heads, self.head_dim)
        j, i = edge_index[0], edge_index[1]
        q = take(self.to_q(dst), i).view(shape)
        k = take(self.to_k(src), j).view(shape)
        v = take(self.to_v(src), j).view(shape)
        if self.has_pos_emb and r is not None:
            r = self.attn_prenorm_r(r)
            k = k + self.to_k_r(r).view(shape)
            v = v + self.to_v_r(r).view(shape)
        alpha = (q * k).sum(-1) * self.head_dim ** -0.5
        alpha = self.attn_drop(segment_softmax(alpha, i, dst.shape[0]))
        message = scatter_sum((v * alpha.unsqueeze(-1)).reshape(-1, self.num_heads * self.head_dim), i,
                              dst.shape[0])
        gate = torch.sigmoid(self.to_g(torch.cat([message, dst], dim=-1)))
        attended = self.to_out(message + gate * (self.to_s(dst) - message))
        out = x_dst + self.attn_postnorm(attended)
        return out + self.ff_postnorm(self.ff_mlp(self.ff_prenorm(out)))


def mlp_layer(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Linear, LayerNorm, ReLU, Linear: QCNet's output heads."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, out_dim))
