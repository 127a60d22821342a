"""The pre-norm transformer block over the tokens of each scene (Forecast-MAE's encoder and its MAE decoder)."""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.layers.drop_path import DropPath
from torch import nn


class TransformerBlock(nn.Module):
    """x + DropPath(MHA(LN(x))), then x + DropPath(MLP(LN(x))): multi-head self-attention (in-projection with
    bias, no extra key/value bias, as Forecast-MAE's `qkv_bias=False`) and a GELU MLP of `mlp_ratio` x width."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, drop_path: float = 0.0,
                 dropout: float = 0.0) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
        self.drop_path1 = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim),
                                 nn.Dropout(dropout))
        self.drop_path2 = DropPath(drop_path)

    def forward(self, x: torch.Tensor, key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, T, D]; `key_padding_mask` [B, T] True for empty slots (every scene needs one real token)."""
        h = self.norm1(x)
        h = self.attn(h, h, h, key_padding_mask=key_padding_mask, need_weights=False)[0]
        x = x + self.drop_path1(h)
        return x + self.drop_path2(self.mlp(self.norm2(x)))
