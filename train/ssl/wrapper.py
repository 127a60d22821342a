"""SmartPretrain (paper §3.2): a model-agnostic SSL wrapper around any Backbone (train/backbones/base.py).

Branches:
- online: `backbone.ssl_embedding(window t)` (by default its `encode`) → training agents' rows → projector →
  predictor = z (TCL query), and the same rows + a gap embedding → reconstruction decoder → window t' in the
  agent's frame (TRL).
- momentum: an EMA copy of encoder + projector, run on window t' under no_grad = z' (TCL keys and positive).

Choices (and why):
- Momentum branch construction: `copy.deepcopy` of the whole backbone module, because `ssl_embedding` is a method of the
  backbone and may read any of its submodules — a copy is the only backbone-agnostic way to run "the same encoder with
  other weights". Only the parameters behind the SSL embedding are averaged: they are found as the parameters whose
  storage `backbone.ssl_state_dict()` returns (by default `encoder_state_dict()`; if none is found, all parameters are
  averaged, with a warning); the copy's decoder is never run. Buffers are copied. Under the paper variant the
  momentum backbone is in eval mode (no dropout: a deterministic target; its own BatchNorms, if any, use the copied
  running statistics), under the released one in train mode; all its parameters have requires_grad False. The
  momentum projector runs under no_grad with batch statistics, as BYOL / MoCo v3 do (eval-mode statistics of an
  EMA'd projector would lag far behind at the start). It exists even with
  use_tcl=False so that `encoder_state_dict("momentum")` works in every ablation.
- Online parameters outside the SSL embedding (the backbone's own decoder) get no SSL gradient; with
  `freeze_non_encoder=True` (default) they are set requires_grad False and those behind it True (a backbone may
  create weights only SSL trains frozen, so that its fine-tuning leaves them alone: QCNet's SSL decoder), so DDP
  needs no find_unused_parameters and `trainable_parameters()` is exactly what SSL trains. This mutates the given
  backbone: fine-tuning builds a fresh one.
- BatchNorm sees only training agents: rows are selected before the projector, so padding and context agents
  never enter its statistics (a defect of the official release).
- BatchNorm under DDP: statistics over the global batch (SyncBatchNorm semantics), implemented by
  `GlobalBatchNorm1d` with a differentiable all-reduce that works on CPU/gloo too (nn.SyncBatchNorm is GPU-only).
  With per-rank statistics (the official code's) the DDP loss would depend on how agents split across ranks; with
  global ones the DDP loss and gradients equal the single-process ones on the global batch (tested).
- Dims, from the official release (github.com/youngzhou1999/SmartPretrain, predictors/qcnet_ssl.py): projector
  D → 4D → 2D, predictor 2D → 1024 → 2D, reconstruction decoder hidden 1024 with LayerNorm; τ = 0.07, m0 = 0.996.
- Gap encoding: the official decoder is told the anchor's start step only (a learned table), so its target is
  ambiguous when the gap varies; here it gets the gap t' - t in seconds (dataset-independent), as fixed Fourier
  features (periods 0.5 s .. 64 s, plus gap/10 s) → Linear → gap_dim (default D).
- The reconstruction decoder reads the SSL embedding (by default the encoder's: what fine-tuning transfers), not
  the projector output as the official code does, and regresses the H×2 positions directly.
- Loss: L = L_TCL + λ·L_TRL (λ = 1), each term optional (not both off).
- `variant` "released" (default, variant.py says why) or "paper": how TCL's negatives and scale, TRL's loss and
  the momentum encoder's mode follow the released code or the paper. A deterministic momentum encoder (eval
  mode) is the paper variant's; the released one runs it in train mode (dropout on).
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Iterator
from typing import cast

import torch
from smartpretrain.train.backbones.base import Backbone
from smartpretrain.train.data.pair_batch import PairBatch
from smartpretrain.train.runtime.per_source import source_terms
from smartpretrain.train.ssl.defaults import DEFAULT_BASE_MOMENTUM, DEFAULT_LAMBDA, DEFAULT_TAU
from smartpretrain.train.ssl.heads import GapEmbedding, ReconstructionDecoder, bn_mlp
from smartpretrain.train.ssl.momentum import ema_update_, momentum_at
from smartpretrain.train.ssl.tcl import tcl_terms
from smartpretrain.train.ssl.trl import RECON_LOSSES, ReconLoss, trl_terms
from smartpretrain.train.ssl.variant import DEFAULT_SSL_VARIANT, ssl_variant
from torch import nn


def _ssl_parameter_names(backbone: Backbone) -> list[str]:
    """Names of the backbone parameters whose storage `ssl_state_dict()` hands out (what `ssl_embedding` uses)."""
    pointers = {v.data_ptr() for v in backbone.ssl_state_dict().values()
                if isinstance(v, torch.Tensor) and v.numel() > 0}
    return [name for name, p in backbone.named_parameters() if p.numel() > 0 and p.data_ptr() in pointers]


class SmartPretrain(nn.Module):
    """Online + momentum branches and the TCL/TRL losses around one backbone (module docstring for choices)."""

    def __init__(
        self,
        backbone: Backbone,
        *,
        tau: float = DEFAULT_TAU,
        lam: float = DEFAULT_LAMBDA,
        use_tcl: bool = True,
        use_trl: bool = True,
        recon_loss: ReconLoss | str | None = None,
        variant: str = DEFAULT_SSL_VARIANT,
        proj_dim: int | None = None,
        proj_hidden: int | None = None,
        pred_hidden: int = 1024,
        recon_hidden: int = 1024,
        gap_dim: int | None = None,
        base_momentum: float = DEFAULT_BASE_MOMENTUM,
        freeze_non_encoder: bool = True,
    ) -> None:
        super().__init__()
        if not (use_tcl or use_trl):
            raise ValueError("at least one of TCL and TRL must be on")
        self.variant = ssl_variant(variant)
        recon_loss = recon_loss or self.variant.recon_loss
        if recon_loss not in RECON_LOSSES:
            raise ValueError(f"unknown reconstruction loss {recon_loss!r}; choose one of {RECON_LOSSES}")
        if tau <= 0:
            raise ValueError(f"tau must be > 0, got {tau}")
        d = backbone.ssl_embed_dim
        self.tau, self.lam, self.use_tcl, self.use_trl = float(tau), float(lam), use_tcl, use_trl
        self.recon_loss = cast(ReconLoss, recon_loss)
        self.base_momentum = float(base_momentum)
        self.steps = backbone.history_steps
        self.backbone = backbone

        names = _ssl_parameter_names(backbone)
        if not names:
            warnings.warn("no backbone parameter found behind ssl_state_dict(); averaging and training all "
                          "backbone parameters (DDP then needs find_unused_parameters=True)", stacklevel=2)
            names = [name for name, _ in backbone.named_parameters()]
        self.ssl_parameter_names: list[str] = names
        keep = set(names)
        for name, p in backbone.named_parameters():
            if name in keep:
                p.requires_grad_(True)  # a backbone may create SSL-only weights frozen (QCNet's SSL decoder)
            elif freeze_non_encoder:
                p.requires_grad_(False)

        proj_dim = proj_dim or 2 * d
        proj_hidden = proj_hidden or 4 * d
        self.projector: nn.Module | None = bn_mlp(d, proj_hidden, proj_dim) if use_tcl else None
        self.predictor: nn.Module | None = bn_mlp(proj_dim, pred_hidden, proj_dim) if use_tcl else None
        gap_dim = gap_dim or d
        self.gap_embedding: GapEmbedding | None = GapEmbedding(gap_dim) if use_trl else None
        self.decoder: ReconstructionDecoder | None = (
            ReconstructionDecoder(d, gap_dim, recon_hidden, self.steps) if use_trl else None)

        self.momentum_backbone: Backbone = copy.deepcopy(backbone)
        self.momentum_projector = copy.deepcopy(self.projector) if self.projector is not None else None
        for module in (self.momentum_backbone, self.momentum_projector):
            if module is not None:
                for p in module.parameters():
                    p.requires_grad_(False)
        self.momentum_backbone.train(self.training and self.variant.momentum_dropout)

    # --- modes and parameters -----------------------------------------------------------------------------------

    def train(self, mode: bool = True) -> SmartPretrain:
        """As nn.Module.train, but the momentum encoder stays in eval mode (deterministic targets) unless the
        variant runs it with dropout (the released code)."""
        super().train(mode)
        self.momentum_backbone.train(mode and self.variant.momentum_dropout)
        return self

    def named_trainable_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """What the optimizer updates: online encoder + heads (never the momentum branch)."""
        for name, p in self.named_parameters():
            if p.requires_grad:
                yield name, p

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for _, p in self.named_trainable_parameters()]

    @torch.no_grad()
    def update_momentum(self, step: int, total_steps: int) -> float:
        """EMA of the momentum encoder (+ projector) at momentum m(step); call after each optimizer step."""
        m = momentum_at(step, total_steps, self.base_momentum)
        ema_update_(self.momentum_backbone, self.backbone, m, parameter_names=self.ssl_parameter_names)
        if self.projector is not None and self.momentum_projector is not None:
            ema_update_(self.momentum_projector, self.projector, m)
        return m

    def encoder_state_dict(self, which: str = "momentum") -> dict[str, torch.Tensor]:
        """The backbone's encoder weights to fine-tune from: the momentum (official default) or online copy."""
        if which == "momentum":
            source = self.momentum_backbone
        elif which == "online":
            source = self.backbone
        else:
            raise ValueError(f"which must be 'momentum' or 'online', got {which!r}")
        return {k: v.detach().clone() for k, v in source.encoder_state_dict().items()}

    # --- forward ------------------------------------------------------------------------------------------------

    def _anchor_embeddings(self, batch: PairBatch) -> torch.Tensor:
        """Online SSL embedding rows of the training agents [N, D] (context and padding rows dropped here)."""
        return self.backbone.ssl_embedding(batch.anchor)[batch.anchor_rows]

    def _decode(self, embedding: torch.Tensor, gap_s: torch.Tensor) -> torch.Tensor:
        assert self.decoder is not None and self.gap_embedding is not None
        return self.decoder(embedding, self.gap_embedding(gap_s.to(embedding.device)))

    def forward(self, batch: PairBatch) -> dict[str, torch.Tensor]:
        """Losses of one batch: "loss" (with graph), "tcl", "trl" (detached; 0 when off), "num_agents", and per
        source dataset of `batch.sources` the sums and counts of each loss's per-agent terms (runtime/per_source.py).

        Under DDP every value is this rank's share, scaled so that DDP's gradient average is the gradient of the
        global-batch loss; the mean over ranks of "loss"/"tcl"/"trl" is the global value.
        """
        h = self._anchor_embeddings(batch)
        zero = h.new_zeros((), dtype=torch.float32)  # the losses are float32 under autocast too
        tcl, trl, loss = zero, zero, zero
        per_agent: dict[str, torch.Tensor] = {}
        if self.use_tcl:
            assert self.projector is not None and self.predictor is not None and self.momentum_projector is not None
            z = self.predictor(self.projector(h))
            with torch.no_grad():
                k = self.momentum_backbone.ssl_embedding(batch.target)[batch.target_rows]
                k = self.momentum_projector(k)
                intra = None
                if self.variant.intra_negatives == "momentum":
                    intra = self.momentum_backbone.ssl_embedding(batch.anchor)[batch.anchor_rows]
                    intra = self.momentum_projector(intra)
            scale = 2.0 * self.tau if self.variant.tcl_scale_2tau else 1.0
            tcl, per_agent["tcl"] = tcl_terms(z, k, self.tau, intra=intra, scale=scale)
            loss = loss + tcl
        if self.use_trl:
            prediction = self._decode(h, batch.gap_s)
            trl, per_agent["trl"] = trl_terms(prediction, batch.recon_target.to(prediction.device), self.recon_loss)
            loss = loss + self.lam * trl
        per_agent["loss"] = per_agent.get("tcl", 0.0) + self.lam * per_agent.get("trl", 0.0)
        by_source: dict[str, torch.Tensor] = {}
        for name, values in per_agent.items():
            by_source.update(source_terms(name, values, batch.source, len(batch.sources)))
        return {"loss": loss, "tcl": tcl.detach(), "trl": trl.detach(),
                "num_agents": torch.tensor(batch.num_agents, device=h.device), **by_source}

    @torch.no_grad()
    def reconstruct(self, batch: PairBatch) -> torch.Tensor:
        """Decoded window t' [N, H, 2] of each training agent, in its frame at the anchor's last step (for
        pictures; call .eval() first for a deterministic encoder)."""
        if not self.use_trl:
            raise RuntimeError("reconstruct needs use_trl=True (there is no decoder)")
        return self._decode(self._anchor_embeddings(batch), batch.gap_s)
