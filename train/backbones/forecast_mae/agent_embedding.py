"""Forecast-MAE's agent (history) encoder: a 1-D convolution tokenizer, three levels of neighbourhood-attention
layers over time with strided-convolution downsampling between them, and a feature-pyramid fusion whose last time
step is the agent's embedding.

Shapes as the official AgentEmbeddingLayer (facts read from jchengai/forecast-mae): level widths w, 2w, 4w (w =
embed_dim / 4, so the output is embed_dim), depths 2-2-2, heads 2-4-8, kernels 3-3-5, MLP ratio 3, stochastic depth
rising linearly from 0 to `drop_path` over the six layers; a LayerNorm on each level's output, a width-3 lateral
convolution of each to the top width, top-down linear upsampling and sums, one more width-3 convolution.
"""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.forecast_mae.neighborhood_attention import NeighborhoodAttention1D
from smartpretrain.train.backbones.layers.drop_path import DropPath
from torch import nn
from torch.nn import functional as F


class NeighborhoodLayer(nn.Module):
    """Pre-norm neighbourhood attention + GELU MLP, each a residual branch with stochastic depth."""

    def __init__(self, dim: int, num_heads: int, kernel_size: int, mlp_ratio: float, drop_path: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = NeighborhoodAttention1D(dim, num_heads, kernel_size)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x)))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class Downsample(nn.Module):
    """Halve the steps and double the width: a stride-2 width-3 convolution (no bias) + LayerNorm."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.reduction = nn.Conv1d(dim, 2 * dim, kernel_size=3, stride=2, padding=1, bias=False)
        self.norm = nn.LayerNorm(2 * dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.reduction(x.transpose(1, 2)).transpose(1, 2))


class AgentEmbedding(nn.Module):
    """[B, C, T] per-step agent features → [B, 4w] (module docstring)."""

    def __init__(self, in_channels: int, width: int, drop_path: float = 0.2, depths: tuple[int, ...] = (2, 2, 2),
                 num_heads: tuple[int, ...] = (2, 4, 8), kernel_sizes: tuple[int, ...] = (3, 3, 5),
                 mlp_ratio: float = 3.0) -> None:
        super().__init__()
        self.tokenizer = nn.Conv1d(in_channels, width, kernel_size=3, padding=1)
        widths = [width * 2**i for i in range(len(depths))]
        rates = torch.linspace(0, drop_path, sum(depths)).tolist()
        self.levels = nn.ModuleList()
        self.downsamples = nn.ModuleList()
        self.norms = nn.ModuleList()
        for level, (dim, depth) in enumerate(zip(widths, depths)):
            first = sum(depths[:level])
            self.levels.append(nn.Sequential(*(NeighborhoodLayer(dim, num_heads[level], kernel_sizes[level],
                                                                 mlp_ratio, rates[first + i]) for i in range(depth))))
            self.norms.append(nn.LayerNorm(dim))
            if level < len(depths) - 1:
                self.downsamples.append(Downsample(dim))
        top = widths[-1]
        self.laterals = nn.ModuleList(nn.Conv1d(dim, top, kernel_size=3, padding=1) for dim in widths)
        self.fuse = nn.Conv1d(top, top, kernel_size=3, padding=1)
        self.out_dim = top

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.tokenizer(x).transpose(1, 2)  # [B, T, w]
        outputs = []
        for level, layers in enumerate(self.levels):
            h = layers(h)
            outputs.append(self.norms[level](h).transpose(1, 2))  # [B, w_l, T_l]
            if level < len(self.downsamples):
                h = self.downsamples[level](h)
        laterals = [conv(out) for conv, out in zip(self.laterals, outputs)]
        for level in range(len(laterals) - 1, 0, -1):
            up = F.interpolate(laterals[level], size=laterals[level - 1].shape[-1], mode="linear",
                               align_corners=False)
            laterals[level - 1] = laterals[level - 1] + up
        return self.fuse(laterals[0])[:, :, -1]
