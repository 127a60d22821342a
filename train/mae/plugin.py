"""Forecast-MAE's masked autoencoder as a registered objective (train/runtime/objective_plugin.py): its options and
how a run builds, trains and exports it. Light at import: the hooks import the model and the loop plug-in when
called. It reconstructs futures (`needs_future`: the backbone's future length comes from the data) and trains
token backbones only (`MaskedTokenBackbone`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from smartpretrain.train.mae.defaults import DEFAULT_AGENT_MASK_RATIO, DEFAULT_LANE_MASK_RATIO, DEFAULT_LOSS_WEIGHTS
from smartpretrain.train.runtime.objective_plugin import EncoderExport, ObjectivePlugin, check_branch
from smartpretrain.train.runtime.options import Option

if TYPE_CHECKING:
    from smartpretrain.train.backbones.base import Backbone
    from smartpretrain.train.mae.model import MaskedAutoencoder
    from smartpretrain.train.mae.objective import MAEObjective
    from torch import nn

OPTIONS = (
    Option("mae_agent_mask_ratio", "Share of the agents with a future whose future is hidden (their history "
           "shown); the others show their history (official 0.5).", float, DEFAULT_AGENT_MASK_RATIO),
    Option("mae_lane_mask_ratio", "Share of lane tokens hidden (official 0.5).", float, DEFAULT_LANE_MASK_RATIO),
    Option("mae_loss_weights", "Weights of the future, history and lane reconstruction losses (official "
           "1, 1, 0.35).", tuple[float, float, float], DEFAULT_LOSS_WEIGHTS),
)


def build_module(backbone: Backbone, options: Mapping[str, Any]) -> MaskedAutoencoder:
    from smartpretrain.train.mae.model import MaskedAutoencoder

    return MaskedAutoencoder(backbone, agent_mask_ratio=options["mae_agent_mask_ratio"],
                             lane_mask_ratio=options["mae_lane_mask_ratio"], loss_weights=options["mae_loss_weights"])


def build_loop(module: nn.Module, options: Mapping[str, Any], seed: int) -> MAEObjective:
    from smartpretrain.train.mae.objective import MAEObjective

    return MAEObjective(module)  # type: ignore[arg-type]


def export(module: nn.Module, options: Mapping[str, Any], branch: str, step: int, total_steps: int) -> EncoderExport:
    """The one encoder an MAE has (its "online" branch; nothing of it is an average)."""
    check_branch(branch)
    if branch == "momentum":
        raise ValueError("an --objective mae run has no momentum branch; export it with --branch auto or online")
    weights = module.encoder_state_dict()  # type: ignore[operator]
    return EncoderExport(weights, "online", 0.0, f"mae encoder of step {step}")


OBJECTIVE = ObjectivePlugin(
    name="mae",
    help="the model's own masked autoencoder on whole scenarios (Forecast-MAE's; token backbones only)",
    build_module=build_module, build_loop=build_loop, export=export, options=OPTIONS, needs_future=True,
    accepts="smartpretrain.train.backbones.base:MaskedTokenBackbone",
    refusal="it masks a model's input tokens: use a token backbone such as forecast_mae, or pre-train {model} "
            "with the default --objective smartpretrain",
)
