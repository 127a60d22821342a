"""SmartPretrain's heads around a backbone's SSL embedding: projector and predictor (TCL), the gap embedding and the
reconstruction decoder (TRL). Dimensions and choices: wrapper.py's module doc."""

from __future__ import annotations

import math

import torch
from smartpretrain.train.runtime.distributed import all_reduce_sum, host_sum
from smartpretrain.train.runtime.precision import autocast_off, full_precision
from torch import nn


class GlobalBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over [n, C] whose training statistics cover all ranks' rows (identical to BatchNorm1d in a
    single process). Eval mode uses the running statistics as usual. Same state_dict as nn.BatchNorm1d.

    Statistics in float32 under autocast (runtime/precision.py); the row count is a host value summed over ranks
    on the host (no device synchronisation in the step)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        if not self.training:
            return super().forward(x)
        if x.dim() != 2:
            raise ValueError(f"GlobalBatchNorm1d expects [n, C], got {tuple(x.shape)}")
        n = host_sum(x.shape[0])
        if n == 0:
            return x
        with autocast_off(x.device):
            x = full_precision(x)
            mean = all_reduce_sum(x.sum(dim=0)) / n
            centred = x - mean
            var = all_reduce_sum((centred * centred).sum(dim=0)) / n  # biased, as BatchNorm normalises with
            y = centred * torch.rsqrt(var + self.eps)
            if self.affine:
                y = y * self.weight + self.bias
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                # momentum None (a cumulative average) reads the step counter: a host read, never the default
                factor = (1.0 / float(self.num_batches_tracked)) if self.momentum is None else self.momentum
                unbiased = var * (n / (n - 1.0)) if n > 1 else var
                self.running_mean.mul_(1.0 - factor).add_(mean.detach(), alpha=factor)
                self.running_var.mul_(1.0 - factor).add_(unbiased.detach(), alpha=factor)
        return y


def bn_mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """The paper's projector / predictor: 2-layer MLP with BatchNorm (global under DDP)."""
    return nn.Sequential(nn.Linear(in_dim, hidden), GlobalBatchNorm1d(hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, out_dim))


class GapEmbedding(nn.Module):
    """Gap t' - t in seconds → [n, dim]: fixed Fourier features (sign-aware: unordered pairs have gap < 0)."""

    def __init__(self, dim: int, num_frequencies: int = 8, min_period_s: float = 0.5, max_period_s: float = 64.0):
        super().__init__()
        periods = torch.logspace(math.log10(min_period_s), math.log10(max_period_s), num_frequencies)
        self.register_buffer("angular", 2.0 * math.pi / periods, persistent=False)
        self.linear = nn.Linear(1 + 2 * num_frequencies, dim)

    def forward(self, gap_s: torch.Tensor) -> torch.Tensor:
        g = gap_s.to(self.angular.dtype).unsqueeze(-1)
        phase = g * self.angular
        return self.linear(torch.cat([g / 10.0, phase.sin(), phase.cos()], dim=-1))


class ReconstructionDecoder(nn.Module):
    """[encoder embedding, gap embedding] → H×2 positions: 2-layer MLP with LayerNorm (paper §4)."""

    def __init__(self, embed_dim: int, gap_dim: int, hidden: int, steps: int):
        super().__init__()
        self.steps = steps
        self.mlp = nn.Sequential(nn.Linear(embed_dim + gap_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, steps * 2))

    def forward(self, embedding: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([embedding, gap], dim=-1)).view(-1, self.steps, 2)
