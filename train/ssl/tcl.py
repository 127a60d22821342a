"""Trajectory contrastive loss (TCL), the paper's Eq. 1, over all training agents of the global batch.

For agent i with online embedding z_i (window t: projector → predictor) and momentum embedding z'_i (window t':
momentum encoder → momentum projector), r the cosine similarity and τ the temperature:

    ℓ_i = -log  exp(r(z_i, z'_i)/τ) / ( Σ_{j≠i} exp(r(z_i, z_j)/τ) + Σ_j exp(r(z_i, z'_j)/τ) )
    L   = (1/N) Σ_i ℓ_i

The denominator holds the intra-repelling pairs (other agents' online embeddings at t, j ≠ i) and the
inter-repelling pairs (every agent's momentum embedding at t', including the positive j = i, exactly as Eq. 1
writes it); N counts the agents of the whole batch, i.e. of all ranks under DDP.

τ defaults to 0.07, the official code's `--contra_t` (the paper gives no value). The released code instead takes
the intra-window negatives from the momentum branch on window t (`intra=` here) and scales the cross entropy by
2τ (`scale=`): the "released" SSL variant (variant.py); Eq. 1 is the default.

DDP: online embeddings are gathered with gradient, momentum ones without; each rank scores its own agents and
returns world_size · Σ_{own i} ℓ_i / N, so that DDP's gradient average over ranks equals the single-process
gradient of L on the global batch, and the mean of the ranks' returned values equals L.

Per agent: `tcl_terms` also returns scale·ℓ_i of this rank's agents (detached), whose mean over any set of agents
(e.g. one source dataset's: runtime/per_source.py) is that set's share of L; the negatives stay the whole batch.

Computed in float32 with autocast off (runtime/precision.py: similarities / 0.07 and a logsumexp over every
agent of the global batch want float32), whatever precision the heads ran in.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from smartpretrain.train.runtime.distributed import all_gather, all_gather_with_grad, gather_sizes, rank, world_size
from smartpretrain.train.runtime.precision import in_fp32
from smartpretrain.train.ssl.defaults import DEFAULT_TAU


def tcl_loss(online: torch.Tensor, momentum: torch.Tensor, tau: float = DEFAULT_TAU, *,
             intra: torch.Tensor | None = None, scale: float = 1.0) -> torch.Tensor:
    """Eq. 1 for this rank's agents: `online` [n, d] (z_i, with gradient), `momentum` [n, d] (z'_i, row i is the
    same agent as online row i). Inputs need not be normalised. Returns this rank's share (see module doc).

    `intra` [n, d]: the embeddings the intra-window negatives come from (row j = agent j's; default `online`,
    with gradient, as Eq. 1; the released code passes the momentum branch's window-t embeddings, used without
    gradient). `scale` multiplies the loss (the released code's 2τ)."""
    return tcl_terms(online, momentum, tau, intra=intra, scale=scale)[0]


@in_fp32
def tcl_terms(online: torch.Tensor, momentum: torch.Tensor, tau: float = DEFAULT_TAU, *,
              intra: torch.Tensor | None = None, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(`tcl_loss`'s value, scale·ℓ_i [n] of this rank's agents, detached): the per-agent terms the loss sums."""
    if online.shape != momentum.shape or online.dim() != 2:
        raise ValueError(f"online {tuple(online.shape)} and momentum {tuple(momentum.shape)} must be equal [n, d]")
    if intra is not None and intra.shape != online.shape:
        raise ValueError(f"intra {tuple(intra.shape)} must match online {tuple(online.shape)}")
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    q = F.normalize(online, dim=-1)
    k = F.normalize(momentum.detach().to(online.dtype), dim=-1)
    sizes = gather_sizes(q.shape[0], q.device)
    total = sum(sizes)
    if total == 0:  # the zero keeps the graph connected (DDP) when the whole batch has no training agent
        return online.sum() * 0.0, online.new_zeros(0, dtype=torch.float32)
    if intra is None:
        intra_all = all_gather_with_grad(q, sizes)
    else:
        intra_all = all_gather(F.normalize(intra.detach().to(q.dtype), dim=-1), sizes)
    k_all = all_gather(k, sizes)
    n = q.shape[0]
    rows = torch.arange(n, device=q.device)
    own = rows + sum(sizes[: rank()])  # global index of each local agent
    intra_logits = (q @ intra_all.T) / tau
    self_pair = torch.zeros_like(intra_logits, dtype=torch.bool)
    self_pair[rows, own] = True
    intra_logits = intra_logits.masked_fill(self_pair, float("-inf"))  # j ≠ i
    inter = (q @ k_all.T) / tau  # all j, the positive included
    positive = inter[rows, own]
    per_agent = torch.logsumexp(torch.cat([intra_logits, inter], dim=1), dim=1) - positive
    return per_agent.sum() * (world_size() / total * scale), per_agent.detach() * scale
