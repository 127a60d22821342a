"""HiVT as a Backbone (../base.py): its data path, networks and training objective.

Pieces: features.py (Scenario → sample → batch), layers.py (the networks; shared blocks in ../layers/). This file
wires them and holds HiVT's loss; __init__.py registers the `hivt64`/`hivt128` presets and the recipes.

`encode` = local encoder + global interactor (before the multi-modal projection), the part pre-training transfers
(`encoder_state_dict`) and whose output is the SSL embedding (the Backbone defaults); `decode` (HiVT's own, not
part of the contract) = the multi-modal projection + the MLP decoder, which (as the official one) also reads each
agent's local-encoder embedding. `forward` computes both embeddings once; `decode(batch, embeddings)` on its own
recomputes the local one from `batch`. The official presets (AV1, H=20, F=30, K=6, 8 heads, 4 temporal and 3
global layers, 50 m local radius) count 653,369 and 2,559,993 parameters; these modules reproduce the same layer
shapes (and counts, exactly).

`lane_spacing_m` (default None: the shards' own map spacing, 1 m by default) joins consecutive centreline points
into longer lane vectors. Agent-lane attention dominates a step on 1 m maps (~3 of ~5 s forward for 32 AV2
windows on 2 CPU cores); HiVT was designed on AV1's sparser centrelines, so 2-5 m is a faithful, cheaper choice.
Agents: `has_labels` = HiVT's recipe: every agent with a valid future step and at least two observed history
steps (the official preprocessing gives no label to an agent observed once, whose frame has no direction).
Which agents are scored is not the model's business (train/tasks/scoring.py).
`frame_heading` (default "displacement", HiVT's rule; "native" = the dataset's measured heading where it has one):
features.py's module doc.
`parity` (../parity.py): "official" is accepted and is the same model as "project": HiVT has no documented
deviation from the official network (the same layer shapes and computation: tests/train/backbones/hivt/
test_hivt_golden.py matches the official modules built with parity=official), so official checkpoints load by name
either way (official.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.base import AgentIndex, Backbone, Prediction
from smartpretrain.train.backbones.hivt.features import LABEL_FIELDS, HiVTBatch, HiVTSample, collate, featurize
from smartpretrain.train.backbones.hivt.layers import GlobalInteractor, LocalEncoder, MLPDecoder
from smartpretrain.train.backbones.layers.init import init_weights
from smartpretrain.train.backbones.parity import DEFAULT_PARITY, check_parity
from smartpretrain.train.runtime.precision import autocast_off, full_precision
from torch import nn
from torch.nn import functional as F

ENCODER_PREFIXES = ("local_encoder.", "global_interactor.")


class HiVT(Backbone):
    """HiVT (Zhou et al., CVPR 2022) as a Backbone (base.py)."""

    label_fields = LABEL_FIELDS

    def __init__(
        self,
        embed_dim: int = 64,
        history_steps: int = 20,
        future_steps: int = 30,
        num_modes: int = 6,
        num_heads: int = 8,
        dropout: float = 0.1,
        num_temporal_layers: int = 4,
        num_global_layers: int = 3,
        local_radius: float = 50.0,
        min_scale: float = 1e-3,
        lane_spacing_m: float | None = None,
        frame_heading: str = "displacement",
        parity: str = DEFAULT_PARITY,
    ) -> None:
        super().__init__(history_steps=history_steps, future_steps=future_steps, num_modes=num_modes,
                         embed_dim=embed_dim)
        self.parity = check_parity(parity, "hivt")  # the same network under both (module doc)
        self.lane_spacing_m = lane_spacing_m
        self.frame_heading = frame_heading
        self.local_radius = local_radius
        self.local_encoder = LocalEncoder(history_steps, embed_dim, num_heads, dropout, num_temporal_layers,
                                          local_radius)
        self.global_interactor = GlobalInteractor(embed_dim, num_heads, num_global_layers, dropout)
        self.decoder = MLPDecoder(embed_dim, future_steps, num_modes, min_scale)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The official initialisation; learnt tokens and categorical embeddings ~ N(0, 0.02²)."""
        self.apply(init_weights)
        for name, param in self.named_parameters():
            if name.rsplit(".", 1)[-1].endswith(("_token", "_embed")):  # bare Parameters, never module weights
                nn.init.normal_(param, mean=0.0, std=0.02)

    # --- data ----------------------------------------------------------------------------------------------

    def featurize(self, scenario: Scenario) -> HiVTSample:
        """Scenario → HiVTSample (decisions in features.py's module doc)."""
        return featurize(scenario, self.history_steps, self.future_steps, self.local_radius, self.lane_spacing_m,
                         self.frame_heading)

    def collate(self, samples: Sequence[HiVTSample]) -> HiVTBatch:
        """Samples → one flat batch (no CUDA, no globals: safe in DataLoader workers)."""
        return collate(samples)

    def to_device(self, batch: HiVTBatch, device: torch.device) -> HiVTBatch:
        return batch.to(device)

    def agent_index(self, batch: HiVTBatch) -> AgentIndex:
        """Row i = agent track_id[i] of scene agent_batch[i]; pose = the agent frame (origin, heading)."""
        return AgentIndex(scene=batch.agent_batch, track_id=list(batch.track_id), origin=batch.origin,
                          heading=batch.heading)

    def has_labels(self, batch: HiVTBatch) -> torch.Tensor:
        """HiVT's recipe: agents with a valid future step (so observed at the current step) and at least two
        observed history steps."""
        return batch.y_valid.any(dim=-1) & (batch.valid.sum(dim=-1) >= 2)

    def targets(self, batch: HiVTBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Future [N, F, 2] in each agent's frame and its validity [N, F]."""
        return batch.y, batch.y_valid

    # --- model ---------------------------------------------------------------------------------------------

    def _local(self, batch: HiVTBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cos, sin = batch.heading.cos(), batch.heading.sin()
        return self.local_encoder(batch, cos, sin), cos, sin

    def encode(self, batch: HiVTBatch) -> torch.Tensor:
        """Global interactor output [N, D]. Reads `batch` only: every derived tensor is a new one."""
        local, cos, sin = self._local(batch)
        return self.global_interactor(local, batch, cos, sin)

    def _predict(self, global_embedding: torch.Tensor, local_embedding: torch.Tensor) -> Prediction:
        loc, scale, logits = self.decoder(global_embedding, local_embedding)
        return Prediction(trajectories=loc, logits=logits, scale=scale)

    def decode(self, batch: HiVTBatch, embeddings: torch.Tensor) -> Prediction:
        """K Laplace trajectories in each agent's frame + mode logits from `encode`'s output (the local
        embedding the decoder also reads is recomputed from `batch`; `forward` avoids that)."""
        return self._predict(embeddings, self._local(batch)[0])

    def forward(self, batch: HiVTBatch) -> Prediction:
        """The supervised path, as the official model: local encoder, global interactor, decoder on both."""
        local, cos, sin = self._local(batch)
        return self._predict(self.global_interactor(local, batch, cos, sin), local)

    def loss(self, batch: HiVTBatch, prediction: Prediction) -> torch.Tensor:
        """HiVT's objective over `has_labels` agents: Laplace NLL of the best mode + soft-target cross entropy.

        Best mode = least summed L2 error over the valid future steps; the classification target is the softmax
        of minus that error per valid step (detached). The NLL is averaged over valid (agent, step, coordinate)
        entries, with the scale clamped at 1e-6 inside the logarithm only (gradient kept), as the official code.
        A batch without labels (a pre-training window) gives a zero that still depends on the prediction.

        Computed with autocast off and half-precision predictions in float32, and without host synchronisation:
        the agents without labels are weighted out rather than selected (a boolean selection sizes its result
        from the device's values), so the means are masked sums over every agent divided by the clamped counts.
        """
        if prediction.scale is None:
            raise ValueError("HiVT's loss needs the Laplace scale of the prediction")
        with autocast_off(prediction.trajectories.device):
            loc, scale, logits = (full_precision(prediction.trajectories), full_precision(prediction.scale),
                                  full_precision(prediction.logits))
            keep = self.has_labels(batch)  # [N]
            mask = batch.y_valid & keep.unsqueeze(-1)  # [N, F]: valid steps of the agents trained on
            target = full_precision(batch.y)
            error = (loc - target.unsqueeze(1)).norm(dim=-1) * mask.unsqueeze(1)  # [N, K, F]
            l2 = error.sum(dim=-1)  # [N, K]
            best = l2.argmin(dim=-1)  # [N]
            pick = best.view(-1, 1, 1, 1).expand(-1, 1, *loc.shape[2:])
            best_loc, best_scale = loc.gather(1, pick).squeeze(1), scale.gather(1, pick).squeeze(1)  # [N, F, 2]
            safe_scale = best_scale + (best_scale.detach().clamp_min(1e-6) - best_scale.detach())
            nll_terms = torch.log(2 * safe_scale) + (target - best_loc).abs() / safe_scale  # [N, F, 2]
            weight = mask.unsqueeze(-1).to(nll_terms.dtype)
            nll = (nll_terms * weight).sum() / (weight.sum() * nll_terms.shape[-1]).clamp_min(1.0)
            steps = mask.sum(dim=-1, keepdim=True).clamp_min(1)
            soft_target = F.softmax(-l2 / steps, dim=-1).detach()
            ce_terms = (-soft_target * F.log_softmax(logits, dim=-1)).sum(dim=-1)  # [N]
            agents = keep.to(ce_terms.dtype)
            ce = (ce_terms * agents).sum() / agents.sum().clamp_min(1.0)
            return nll + ce

    def encoder_state_dict(self) -> dict[str, torch.Tensor]:
        """Local encoder + global interactor weights (everything `encode` uses)."""
        return {k: v for k, v in self.state_dict().items() if k.startswith(ENCODER_PREFIXES)}
