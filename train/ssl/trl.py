"""Trajectory reconstruction loss (TRL): window t' of each training agent decoded from its window-t embedding.

The paper: "the average L1 distance between the reconstructed trajectories and the ground truth" — the mean
absolute error over agents, steps and both coordinates (metres). `kind="smooth_l1"`: SmoothL1 (β = 1 m) averaged
the same way; `kind="smooth_l1_sum"`: the released code's (`nn.SmoothL1Loss` summed over x and y, then averaged
over agents and steps: twice "smooth_l1"). Every training agent is valid on all steps of both windows
(train/data/views.py), so there is no mask.

DDP: each rank returns world_size · Σ_own |error| / (N_global · H · 2), so that DDP's gradient average equals the
single-process gradient on the global batch and the ranks' mean equals the global loss.

Per agent: `trl_terms` also returns each agent's own loss (its error averaged over steps and coordinates, summed
over x and y for "smooth_l1_sum"; detached): their mean over all agents is the loss, over one source dataset's
agents that source's (runtime/per_source.py).

Computed in float32 with autocast off (runtime/precision.py), whatever precision the decoder ran in.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from smartpretrain.train.runtime.distributed import host_sum, world_size
from smartpretrain.train.runtime.precision import in_fp32

ReconLoss = Literal["l1", "smooth_l1", "smooth_l1_sum"]
RECON_LOSSES: tuple[str, ...] = ("l1", "smooth_l1", "smooth_l1_sum")


def trl_loss(prediction: torch.Tensor, target: torch.Tensor, kind: ReconLoss = "l1",
             beta: float = 1.0) -> torch.Tensor:
    """Reconstruction loss of `prediction` vs `target` (both [n, H, 2]); this rank's share (module doc)."""
    return trl_terms(prediction, target, kind, beta)[0]


@in_fp32
def trl_terms(prediction: torch.Tensor, target: torch.Tensor, kind: ReconLoss = "l1",
              beta: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(`trl_loss`'s value, each agent's own loss [n], detached) (module doc)."""
    if prediction.shape != target.shape:
        raise ValueError(f"prediction {tuple(prediction.shape)} and target {tuple(target.shape)} differ")
    if kind == "l1":
        error = (prediction - target).abs()
    elif kind in ("smooth_l1", "smooth_l1_sum"):
        error = F.smooth_l1_loss(prediction, target, reduction="none", beta=beta)
    else:
        raise ValueError(f"unknown reconstruction loss {kind!r}; choose one of {RECON_LOSSES}")
    count = host_sum(error.numel())  # a host count summed on the host: no device synchronisation
    coordinates = error.shape[-1] if kind == "smooth_l1_sum" else 1
    per_agent = error.detach().flatten(1).mean(1) * coordinates
    if count == 0:
        return prediction.sum() * 0.0, per_agent
    per_coordinate = error.sum() * (world_size() / count)
    return (per_coordinate * error.shape[-1] if kind == "smooth_l1_sum" else per_coordinate), per_agent
