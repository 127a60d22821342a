"""The two ways SmartPretrain's losses are weighted: as the paper writes them, and as the released code computes
them. `sp-train pretrain --ssl-variant paper|released`; docs/figures.md says which one the benchmark favours.

paper (the paper's Eq. 1 and §3.2.2; ICLR 2025):
- TCL: for agent i, positive = its momentum embedding of window t'; negatives in the denominator = the other
  agents' ONLINE embeddings of window t (with gradient) and every agent's momentum embedding of window t';
  the mean over agents of the InfoNCE term, unscaled.
- TRL: mean absolute error (L1) over agents, steps and both coordinates.
- Momentum encoder: a deterministic target (eval mode, no dropout).

released (github.com/youngzhou1999/SmartPretrain, predictors/qcnet_ssl.py, read for facts):
- TCL: the intra-window negatives are the other agents' MOMENTUM embeddings of window t (no gradient: an extra
  momentum forward on the anchor window), and the cross entropy is multiplied by 2τ (a MoCo v3 habit: at
  τ = 0.07, 14x less weight on TCL relative to TRL than Eq. 1).
- TRL: SmoothL1 (β = 1 m) summed over x and y, averaged over agents and steps (twice the per-coordinate mean).
- Momentum encoder: runs in train mode (the Lightning module never puts it in eval), so dropout is on.
Not reproduced, because they are defects rather than choices: BatchNorm statistics over padded agents, the
weight-decay ramp over the no-decay group, the reconstruction decoder told the anchor's start but not the gap.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SSLVariant:
    name: str
    intra_negatives: str  # "online" (with gradient) or "momentum" (window t through the momentum branch)
    tcl_scale_2tau: bool
    recon_loss: str  # a name of trl.RECON_LOSSES
    momentum_dropout: bool  # the momentum encoder in train mode


SSL_VARIANTS: dict[str, SSLVariant] = {
    "paper": SSLVariant("paper", intra_negatives="online", tcl_scale_2tau=False, recon_loss="l1",
                        momentum_dropout=False),
    "released": SSLVariant("released", intra_negatives="momentum", tcl_scale_2tau=True, recon_loss="smooth_l1_sum",
                           momentum_dropout=True),
}
# The default is the one bench/pretrain_effect.py favours on the generated benchmark (docs/figures.md).
DEFAULT_SSL_VARIANT = "released"


def ssl_variant(name: str) -> SSLVariant:
    if name not in SSL_VARIANTS:
        raise ValueError(f"unknown SSL variant {name!r}; choose one of {', '.join(SSL_VARIANTS)}")
    return SSL_VARIANTS[name]
