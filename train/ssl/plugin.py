"""SmartPretrain as a registered objective (train/runtime/objective_plugin.py): its options and how a run builds,
trains and exports it. Light at import: the hooks import the wrapper and the loop plug-in when called."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from smartpretrain.train.runtime.objective_plugin import EncoderExport, ObjectivePlugin
from smartpretrain.train.runtime.options import Option
from smartpretrain.train.ssl.branches import MAX_INIT_WEIGHT
from smartpretrain.train.ssl.defaults import (
    DEFAULT_BASE_MOMENTUM,
    DEFAULT_LAMBDA,
    DEFAULT_PAIR_SAMPLING,
    DEFAULT_TAU,
    PAIR_SAMPLING_NAMES,
    RECON_LOSS_NAMES,
)
from smartpretrain.train.ssl.variant import DEFAULT_SSL_VARIANT, SSL_VARIANTS

if TYPE_CHECKING:
    from smartpretrain.train.backbones.base import Backbone
    from smartpretrain.train.ssl.objective import SmartPretrainObjective
    from smartpretrain.train.ssl.wrapper import SmartPretrain
    from torch import nn

OPTIONS = (
    Option("tau", "TCL temperature (the official code's).", float, DEFAULT_TAU),
    Option("lam", "Weight of the reconstruction loss: L = L_TCL + lam * L_TRL.", float, DEFAULT_LAMBDA),
    Option("tcl", "Contrastive loss (ablation: --no-tcl).", bool, True),
    Option("trl", "Trajectory reconstruction loss (--no-trl).", bool, True),
    Option("recon_loss", "Override the variant's reconstruction loss: " + ", ".join(RECON_LOSS_NAMES) + ".", str,
           None, choices=RECON_LOSS_NAMES),
    Option("ssl_variant", "released: as the official code (TCL negatives from the momentum branch, loss x 2 tau; "
           "SmoothL1 summed over x, y; dropout in the momentum encoder); paper: TCL as Eq. 1, TRL = L1, "
           "deterministic momentum encoder. See train/ssl/variant.py; the default is what bench/pretrain_effect.py "
           "favours.", str, DEFAULT_SSL_VARIANT, choices=tuple(SSL_VARIANTS)),
    Option("base_momentum", "EMA momentum at step 0 (cosine to 1.0).", float, DEFAULT_BASE_MOMENTUM),
    Option("ordered", "Window t' after window t (--unordered: either order).", bool, True,
           flag="--ordered/--unordered"),
    Option("pair_sampling", "How (t, t') are drawn: uniform over all valid pairs, or anchor-first (the official "
           "code: t uniform, then t' uniform after it).", str, DEFAULT_PAIR_SAMPLING, choices=PAIR_SAMPLING_NAMES),
)


def build_module(backbone: Backbone, options: Mapping[str, Any]) -> SmartPretrain:
    from smartpretrain.train.ssl.wrapper import SmartPretrain

    return SmartPretrain(backbone, tau=options["tau"], lam=options["lam"], use_tcl=options["tcl"],
                         use_trl=options["trl"], recon_loss=options["recon_loss"], variant=options["ssl_variant"],
                         base_momentum=options["base_momentum"])


def build_loop(module: nn.Module, options: Mapping[str, Any], seed: int) -> SmartPretrainObjective:
    from smartpretrain.train.ssl.objective import SmartPretrainObjective

    return SmartPretrainObjective(module, seed=seed, ordered=options["ordered"],  # type: ignore[arg-type]
                                  sampling=options["pair_sampling"])


def export(module: nn.Module, options: Mapping[str, Any], branch: str, step: int, total_steps: int) -> EncoderExport:
    """The momentum or the online encoder (`branch`: branches.py), with how much of the momentum one is still its
    random initialisation."""
    from smartpretrain.train.ssl.branches import choose_branch

    branch, weight = choose_branch(branch, step, total_steps, options["base_momentum"])
    note = (f"{branch} encoder of step {step} (the momentum encoder still holds {weight:.0%} of its "
            f"initialisation)")
    warning = ("that momentum encoder is mostly random; train longer or export --branch online"
               if branch == "momentum" and weight > MAX_INIT_WEIGHT else None)
    return EncoderExport(module.encoder_state_dict(branch), branch, weight, note, warning)  # type: ignore[operator]


OBJECTIVE = ObjectivePlugin(
    name="smartpretrain",
    help="TCL + TRL on window pairs, online and momentum branches (the paper's)",
    build_module=build_module, build_loop=build_loop, export=export, options=OPTIONS,
)
