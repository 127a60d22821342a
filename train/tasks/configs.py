"""The options of `sp-train pretrain` and `sp-train finetune`, stored as each run's config.json.

Torch-free at import (the methods import what they build), so that the CLI takes its option defaults from these
classes: every default is written once, here or in the modules these import (ssl/defaults.py, ssl/variant.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from smartpretrain.train.mae.defaults import DEFAULT_AGENT_MASK_RATIO, DEFAULT_LANE_MASK_RATIO, DEFAULT_LOSS_WEIGHTS
from smartpretrain.train.runtime.run_config import RunConfig
from smartpretrain.train.ssl.defaults import DEFAULT_BASE_MOMENTUM, DEFAULT_LAMBDA, DEFAULT_TAU
from smartpretrain.train.ssl.variant import DEFAULT_SSL_VARIANT

DEFAULT_PROBE_SCENARIOS = 128  # held-out scenarios the probes read
DEFAULT_PROBE_BATCH = 32  # scenarios per retrieval batch: its candidates, so its chance level

if TYPE_CHECKING:
    from smartpretrain.train.backbones import Backbone
    from smartpretrain.train.runtime.objective import Objective
    from smartpretrain.train.ssl.wrapper import SmartPretrain
    from torch import nn

DEFAULT_PAIR_SAMPLING = "uniform"
OBJECTIVES = ("smartpretrain", "mae")  # the first is the default


@dataclass
class PretrainConfig(RunConfig):
    """Every option of a pre-training run (the shared ones in RunConfig)."""

    command: ClassVar[str] = "pretrain"

    out: str = "runs/pretrain"
    weights: list[float] | None = None
    tau: float = DEFAULT_TAU
    lam: float = DEFAULT_LAMBDA
    tcl: bool = True
    trl: bool = True
    recon_loss: str | None = None  # None: the SSL variant's
    ssl_variant: str = DEFAULT_SSL_VARIANT
    base_momentum: float = DEFAULT_BASE_MOMENTUM
    ordered: bool = True
    pair_sampling: str = DEFAULT_PAIR_SAMPLING
    # Which pre-training: SmartPretrain (TCL + TRL on window pairs) or the model's own masked autoencoder
    # (Forecast-MAE's, on whole scenarios: train/mae/), with the official mask ratios and loss weights.
    objective: str = OBJECTIVES[0]
    mae_agent_mask_ratio: float = DEFAULT_AGENT_MASK_RATIO
    mae_lane_mask_ratio: float = DEFAULT_LANE_MASK_RATIO
    mae_loss_weights: tuple[float, float, float] = DEFAULT_LOSS_WEIGHTS
    # Representation probes of the online encoder on a fixed held-out set (train/probe/): at step 0, every
    # `probe_every` steps and at the end, into metrics.csv and TensorBoard; 0 = off.
    probe_every: int = 0
    probe_shards: list[str] | None = None
    probe_scenarios: int = DEFAULT_PROBE_SCENARIOS
    probe_batch_size: int = DEFAULT_PROBE_BATCH

    def backbone(self) -> Backbone:
        from smartpretrain.train.backbones import build
        from smartpretrain.train.backbones.registry import pretrain_options

        options = {**pretrain_options(self.model), **self.model_options}  # the family's, then the run's
        if self.history_steps is not None:
            options["history_steps"] = self.history_steps
        return build(self.model, **options)

    def wrapper(self, backbone: Backbone) -> SmartPretrain:
        from smartpretrain.train.ssl.wrapper import SmartPretrain

        return SmartPretrain(backbone, tau=self.tau, lam=self.lam, use_tcl=self.tcl, use_trl=self.trl,
                             recon_loss=self.recon_loss, variant=self.ssl_variant,
                             base_momentum=self.base_momentum)

    def trained_module(self, backbone: Backbone) -> nn.Module:
        """What the run trains around `backbone`: the SmartPretrain wrapper or the MAE (what checkpoints hold)."""
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.objective == "mae":
            from smartpretrain.train.mae.model import MaskedAutoencoder

            return MaskedAutoencoder(backbone, agent_mask_ratio=self.mae_agent_mask_ratio,
                                     lane_mask_ratio=self.mae_lane_mask_ratio, loss_weights=self.mae_loss_weights)
        return self.wrapper(backbone)

    def plug_in(self, model: nn.Module) -> Objective:
        """The loop's objective for `model` (from `trained_module()`)."""
        if self.objective == "mae":
            from smartpretrain.train.mae.objective import MAEObjective

            return MAEObjective(model)  # type: ignore[arg-type]
        from smartpretrain.train.ssl.objective import SmartPretrainObjective

        return SmartPretrainObjective(model, seed=self.seed, ordered=self.ordered,  # type: ignore[arg-type]
                                      sampling=self.pair_sampling)



@dataclass
class FinetuneConfig(RunConfig):
    """Every option of a fine-tuning run (the shared ones in RunConfig); unset schedule options come from the
    model's fine-tuning recipe (HiVT's: 64 epochs, AdamW 5e-4, weight decay 1e-4, cosine without warm-up)."""

    command: ClassVar[str] = "finetune"

    out: str = "runs/finetune"
    init: str | None = None  # encoder file from `sp-train export-encoder`; None = from scratch
    future_steps: int | None = None  # None: from the data (native steps after the current step)
