"""Embedding health: collapse shows as a low effective rank and a mean pairwise cosine near 1."""

from __future__ import annotations

import torch


def effective_rank(embeddings: torch.Tensor) -> float:
    """exp(entropy) of the normalised singular values of the centred embeddings [N, D] (Roy & Vetterli 2007):
    D for a spread-out isotropic cloud, 1 when every row lies on one line; 0 for fewer than two rows."""
    if embeddings.shape[0] < 2:
        return 0.0
    x = embeddings.double()
    singular = torch.linalg.svdvals(x - x.mean(dim=0, keepdim=True))
    total = singular.sum()
    if total <= 0:
        return 0.0
    p = singular / total
    p = p[p > 0]
    return float(torch.exp(-(p * p.log()).sum()))


def mean_pairwise_cosine(embeddings: torch.Tensor) -> float:
    """Mean cosine similarity over distinct pairs of rows (uncentred: a collapsed encoder gives ~1)."""
    n = embeddings.shape[0]
    if n < 2:
        return 0.0
    z = torch.nn.functional.normalize(embeddings.double(), dim=-1)
    total = z.sum(dim=0)
    # sum over i != j of z_i . z_j = |sum z|^2 - sum |z_i|^2, without the N x N matrix
    off_diagonal = total.dot(total) - (z * z).sum()
    return float(off_diagonal / (n * (n - 1)))
