"""HPNet's objective: the prediction made at every history step is supervised, as in the official training step.

For the prediction at step s the target is the agent's positions at s+1 .. s+F (history steps and then the future
labels), observed ones only. Per (agent, step) the best mode has the least summed L2 error of its *proposal*; the
loss is the Huber (SmoothL1, β 1, summed over x and y, averaged over observed target steps) of the best proposal,
plus that of the best refined trajectory, plus the negative log-likelihood of the best mode under the mode
probabilities. Trained (agent, step) pairs: the last `num_visible_steps` steps up to s observed (the official
predict mask), and — unlike the official, which also gives a mode label to a row with no observed target (always
mode 0) — at least one observed target step; `official_rows` (parity=official) classifies those rows too, so the
loss is the official one. Coordinates are the scene frame (the official: the city frame; both are the same up to a
translation).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from smartpretrain.train.backbones.hpnet.features import HPNetBatch
from torch.nn import functional as F


def predicted_steps(valid: torch.Tensor, num_visible_steps: int) -> torch.Tensor:
    """Bool [N, H]: steps whose last `num_visible_steps` steps (itself included) are all observed."""
    run = torch.zeros_like(valid, dtype=torch.long)
    count = torch.zeros(valid.shape[0], dtype=torch.long, device=valid.device)
    for s in range(valid.shape[1]):
        count = torch.where(valid[:, s], count + 1, torch.zeros_like(count))
        run[:, s] = count
    return run >= num_visible_steps


def step_targets(batch: HPNetBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Targets [N, H, F, 2] (scene frame) and their observation mask [N, H, F] of every history step."""
    future = batch.future.shape[1]
    track = torch.cat([batch.positions, batch.future], dim=1)[:, 1:]  # [N, H + F - 1, 2]
    seen = torch.cat([batch.valid, batch.future_valid], dim=1)[:, 1:]
    return track.unfold(1, future, 1).transpose(-1, -2), seen.unfold(1, future, 1)


@dataclass
class LossTerms:
    """The three terms of the loss and what they were computed on: `rows` [N, H] the trained (agent, step) pairs,
    `best` [m] the winning mode of each (the classification label), in row order."""

    reg_proposal: torch.Tensor
    reg_refined: torch.Tensor
    classification: torch.Tensor
    rows: torch.Tensor
    best: torch.Tensor

    @property
    def total(self) -> torch.Tensor:
        return self.reg_proposal + self.reg_refined + self.classification


def loss_terms(batch: HPNetBatch, proposal: torch.Tensor, refined: torch.Tensor, step_logits: torch.Tensor,
               num_visible_steps: int, official_rows: bool = False) -> LossTerms | None:
    """The loss's terms from the per-step predictions ([N, H, K, F, 2] proposals and refinements, [N, H, K]
    logits); None when no row is trained."""
    target, mask = step_targets(batch)
    rows = predicted_steps(batch.valid, num_visible_steps)  # [N, H]
    if not official_rows:
        rows = rows & mask.any(dim=-1)
    if not bool(rows.any()):
        return None
    target, mask = target[rows], mask[rows]  # [m, F, 2], [m, F]
    proposal, refined, logits = proposal[rows], refined[rows], step_logits[rows]  # [m, K, F, 2], [m, K]
    error = ((proposal.detach() - target.unsqueeze(1)).norm(dim=-1) * mask.unsqueeze(1)).sum(dim=-1)
    best = error.argmin(dim=-1)
    pick = torch.arange(best.shape[0], device=best.device)
    observed = target[mask]
    if observed.shape[0]:
        reg_proposal = F.smooth_l1_loss(proposal[pick, best][mask], observed, reduction="none").sum(-1).mean()
        reg_refined = F.smooth_l1_loss(refined[pick, best][mask], observed, reduction="none").sum(-1).mean()
    else:  # official rows only: every trained row without a target (the official gives NaN here)
        reg_proposal, reg_refined = proposal.sum() * 0.0, refined.sum() * 0.0
    classification = F.cross_entropy(logits, best)
    return LossTerms(reg_proposal, reg_refined, classification, rows, best)


def hpnet_loss(batch: HPNetBatch, proposal: torch.Tensor, refined: torch.Tensor, step_logits: torch.Tensor,
               num_visible_steps: int, official_rows: bool = False) -> torch.Tensor:
    """Scalar loss from the per-step predictions (`loss_terms`); zero with a graph when no row is trained."""
    terms = loss_terms(batch, proposal, refined, step_logits, num_visible_steps, official_rows)
    if terms is None:
        return (proposal.sum() + refined.sum() + step_logits.sum()) * 0.0
    return terms.total
