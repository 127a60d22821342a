"""The official Forecast-MAE checkpoints (github.com/jchengai/forecast-mae) as this project's weights.

Both official LightningModules (trainer_forecast.py, trainer_mae.py) hold their network as `self.net`, so their
checkpoints' `state_dict` names are `net.<ModelForecast or ModelMAE name>`; both are accepted, with or without
that prefix. The forecasting model maps onto `forecast_mae` (1,923,357 parameters, the official shapes under
both parity modes; `parity=official` also gives the official data rules); ModelMAE's encoder is ModelForecast's
(same names), its decoder maps onto train/mae's MaskedAutoencoder (`mae_to_project`).

Names: the history/future encoder's `embed.proj` / `levels.l.blocks.i` / `levels.l.downsample` / `norm<l>` /
`lateral_convs` / `fpn_conv` are our tokenizer / levels.l.i / downsamples.l / norms.l / laterals / fuse, its MLP
`fc1`/`fc2` our `mlp.0`/`mlp.2`; the transformer blocks' `fc1`/`fc2` our `mlp.0`/`mlp.3`; the PointNet's
`first_conv`/`second_conv` our `first`/`second`; `[1, 1, D]` parameters (lane type embedding, mask tokens) ours
`[D]`; the MAE's `<group>_mask_token` and `<group>_pred` our `mask_tokens.<group>` and `heads.<group>`.
"""

from __future__ import annotations

import re

import torch
from smartpretrain.train.backbones.official import OfficialCheckpoint, StateDict

LIGHTNING_PREFIX = "net."  # the official trainers' attribute holding the network
_AGENT_ENCODER = re.compile(r"^(hist_embed|future_embed)\.(.+)$")
_BLOCK = re.compile(r"^((?:decoder_)?blocks\.\d+\.mlp\.)fc([12])\.(.+)$")
_GROUPS = ("history", "future", "lane")
# ModelForecast tensors kept as they are (ours has the same module there)
_SAME = ("actor_type_embed", "pos_embed.", "norm.", "decoder.", "dense_predictor.", "blocks.")
# ModelMAE's decoder tensors kept as they are in MaskedAutoencoder
_MAE_SAME = ("decoder_embed.", "decoder_pos_embed.", "decoder_norm.", "decoder_blocks.")


def _agent_encoder_part(rest: str) -> str | None:
    """A name inside the official AgentEmbeddingLayer → ours (agent_embedding.py); None if it has no such name."""
    for pattern, replacement in (
        (r"^embed\.proj\.", "tokenizer."),
        (r"^levels\.(\d+)\.blocks\.(\d+)\.mlp\.fc1\.", r"levels.\1.\2.mlp.0."),
        (r"^levels\.(\d+)\.blocks\.(\d+)\.mlp\.fc2\.", r"levels.\1.\2.mlp.2."),
        (r"^levels\.(\d+)\.blocks\.(\d+)\.", r"levels.\1.\2."),
        (r"^levels\.(\d+)\.downsample\.", r"downsamples.\1."),
        (r"^norm(\d+)\.", r"norms.\1."),
        (r"^lateral_convs\.", "laterals."),
        (r"^fpn_conv\.", "fuse."),
    ):
        renamed, hits = re.subn(pattern, replacement, rest)
        if hits:
            return renamed
    return None


def _block_name(block: re.Match) -> str:
    """A transformer block's official MLP name (`fc1` / `fc2`) → ours (`mlp.0` / `mlp.3`)."""
    return f"{block.group(1)}{'0' if block.group(2) == '1' else '3'}.{block.group(3)}"


def _strip(name: str) -> str:
    return name[len(LIGHTNING_PREFIX):] if name.startswith(LIGHTNING_PREFIX) else name


def backbone_name(name: str) -> str | None:
    """An official ModelForecast / ModelMAE tensor name (prefix `net.` or none) → the ForecastMAE backbone's name
    (`future_embed.*`: the backbone's once the MAE enables it); None for the MAE decoder's tensors; a ValueError
    for a name neither model has."""
    original, name = name, _strip(name)
    encoder = _AGENT_ENCODER.match(name)
    part = _agent_encoder_part(encoder.group(2)) if encoder else None
    if part is not None:
        return f"{encoder.group(1)}.{part}"
    block = _BLOCK.match(name)
    if block:
        return None if name.startswith("decoder_") else _block_name(block)
    if name.startswith("lane_embed.first_conv."):
        return "lane_embed.first." + name[len("lane_embed.first_conv."):]
    if name.startswith("lane_embed.second_conv."):
        return "lane_embed.second." + name[len("lane_embed.second_conv."):]
    if name == "lane_type_embed" or name.startswith(_SAME):
        return name
    if name.startswith(_MAE_SAME) or name in {f"{g}_mask_token" for g in _GROUPS} or \
            name.split(".")[0] in {f"{g}_pred" for g in _GROUPS}:
        return None
    raise ValueError(f"forecast_mae: {original!r} is not a tensor of the official ModelForecast or ModelMAE")


def _shaped(name: str, value: torch.Tensor) -> torch.Tensor:
    """[1, 1, D] official parameters are [D] here."""
    return value.reshape(-1) if name in ("lane_type_embed",) or name.startswith("mask_tokens.") else value


def to_project(weights: StateDict) -> StateDict:
    """Official ModelForecast (or ModelMAE) weights → the `forecast_mae` backbone's state dict. Of a ModelMAE
    checkpoint that is its encoder (the forecasting heads then come from fine-tuning); its decoder and future
    encoder are pre-training only and left out."""
    out = {}
    for name, value in weights.items():
        ours = backbone_name(name)
        if ours is not None and not ours.startswith("future_embed."):
            out[ours] = _shaped(ours, value)
    return out


def mae_to_project(weights: StateDict) -> StateDict:
    """Official ModelMAE weights (or ModelForecast's plus the MAE-only tensors) → train/mae's MaskedAutoencoder
    around a `forecast_mae` backbone (backbone tensors under `backbone.`)."""
    out = {}
    for name, value in weights.items():
        bare = _strip(name)
        ours = backbone_name(bare)
        if ours is not None:
            out[f"backbone.{ours}"] = _shaped(ours, value)
            continue
        block = _BLOCK.match(bare)
        if block:
            ours = _block_name(block)
        elif bare.endswith("_mask_token"):
            ours = f"mask_tokens.{bare[:-len('_mask_token')]}"
        elif bare.split(".")[0].endswith("_pred"):
            group, _, rest = bare.partition(".")
            ours = f"heads.{group[:-len('_pred')]}.{rest}"
        else:
            ours = bare  # decoder_embed / decoder_pos_embed / decoder_norm
        out[ours] = _shaped(ours, value)
    return out


OFFICIAL_CHECKPOINT = OfficialCheckpoint(
    family="forecast_mae", preset="forecast_mae", to_project=to_project,
    description="Forecast-MAE (Cheng et al., ICCV 2023), github.com/jchengai/forecast-mae: the Lightning checkpoints "
                "of its fine-tuning or scratch training (ModelForecast, net.*), or of its MAE pre-training "
                "(ModelMAE, net.*: the encoder)")
