"""The MAE around a MaskedTokenBackbone (train/backbones/base.py): hide tokens, encode the visible ones with the
backbone's own blocks, decode every token with a light transformer, reconstruct the hidden ones.

As the official Forecast-MAE pre-training model (facts from jchengai/forecast-mae, model_mae.py): the encoded
visible tokens go through a linear embedding, each hidden token is replaced by its group's learnt mask token, a
position embedding MLP over the token's pose (centre, cos, sin) is added to all, then `decoder_depth` (4) pre-norm
transformer blocks and a LayerNorm over every token of the scene, and one linear head per group regresses the
token's points: the agent's future (F × 2, in the Prediction frame), its history relative to its last observed
position (H × 2), a lane's points relative to its centre (P × 2). Losses over the hidden tokens' valid points
only: L1 for future and history, MSE for lanes, weighted 1, 1, 0.35 (the official weights).

Padding differs from the official code when a batch holds two or more scenes: the official encoder's key-padding
mask is a float tensor (pad_sequence of float zeros with padding value 1.0), which MultiheadAttention adds to the
attention logits, so every padded slot (a zero token) is attended, its logit raised by 1, instead of being masked;
here padded slots are masked (a boolean mask; the official decoder's mask is boolean too). With one scene per
batch (nothing padded) both agree; with more, the official losses and gradients include those slots, so numbers
of the official MAE pre-training are not comparable with this objective's.

The backbone's forecasting heads get no gradient here and are frozen (requires_grad False, as SmartPretrain
freezes them), so DDP needs no find_unused_parameters; every other parameter enters each step's graph (a zero
term keeps a group without hidden tokens in it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from smartpretrain.train.backbones.base import Backbone, MaskedTokenBackbone, Tokens
from smartpretrain.train.backbones.layers.scene_tokens import SceneLayout
from smartpretrain.train.backbones.layers.transformer import TransformerBlock
from smartpretrain.train.mae.defaults import DEFAULT_AGENT_MASK_RATIO, DEFAULT_LANE_MASK_RATIO, DEFAULT_LOSS_WEIGHTS
from smartpretrain.train.mae.masking import complementary_agent_mask, lane_mask
from smartpretrain.train.runtime.objective_plugin import UnsupportedBackbone
from smartpretrain.train.runtime.per_source import COUNT_PREFIX, SUM_PREFIX, source_terms
from torch import nn
from torch.nn import functional as F

GROUPS = ("history", "future", "lane")


def check_backbone(backbone: Backbone, name: str | None = None) -> None:
    """Refuse, with a message naming the backbone, any backbone that is not a MaskedTokenBackbone."""
    if not isinstance(backbone, MaskedTokenBackbone):
        label = name or type(backbone).__name__
        raise UnsupportedBackbone(
            f"--objective mae masks a model's input tokens, and {label} ({type(backbone).__name__}) does not expose "
            f"them (it is not a MaskedTokenBackbone); use a token backbone such as forecast_mae, or pre-train "
            f"{label} with the default --objective smartpretrain")


def _errors_by_row(prediction: torch.Tensor, target: torch.Tensor, rows: torch.Tensor, points: torch.Tensor,
                   kind: str) -> tuple[torch.Tensor, torch.Tensor]:
    # per token row: the summed L1 / squared error over its hidden valid points' coordinates, and how many (the
    # per-source split of `_reconstruction`'s mean; detached, no host read)
    chosen = (rows[:, None] & points)[..., None].expand_as(prediction)
    difference = (prediction.detach() - target).float()
    error = difference.abs() if kind == "l1" else difference.square()
    return torch.where(chosen, error, 0.0).flatten(1).sum(1), chosen.flatten(1).sum(1).float()


def _per_source(terms: dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]], weights: dict[str, float],
                scene_source: torch.Tensor, num_sources: int) -> dict[str, torch.Tensor]:
    # each term's error sum and count per source (rows' sources from `codes`); "loss" per source = the weighted
    # sum of the source's own term means, counted in scenes
    out: dict[str, torch.Tensor] = {}
    total = scene_source.new_zeros(num_sources, dtype=torch.float32)
    for name, (sums, counts, codes) in terms.items():
        part = source_terms(name, sums, codes, num_sources, counts=counts)
        out.update(part)
        total = total + weights[name] * part[SUM_PREFIX + name] / part[COUNT_PREFIX + name].clamp(min=1.0)
    scenes = torch.ones_like(scene_source, dtype=torch.float32)
    out.update(source_terms("loss", scenes, scene_source, num_sources))
    out[SUM_PREFIX + "loss"] = total * out[COUNT_PREFIX + "loss"]
    return out


def _reconstruction(prediction: torch.Tensor, target: torch.Tensor, rows: torch.Tensor, points: torch.Tensor,
                    kind: str) -> torch.Tensor:
    """Mean L1 or MSE over the valid points of the hidden rows; a zero with a graph when there are none."""
    chosen = rows[:, None] & points
    if not bool(chosen.any()):
        return prediction.sum() * 0.0
    p, t = prediction[chosen], target[chosen]
    return F.l1_loss(p, t) if kind == "l1" else F.mse_loss(p, t)


class MaskedAutoencoder(nn.Module):
    """Mask → encode visible (backbone) → decode all → reconstruct hidden (module docstring)."""

    def __init__(self, backbone: Backbone, *, agent_mask_ratio: float = DEFAULT_AGENT_MASK_RATIO,
                 lane_mask_ratio: float = DEFAULT_LANE_MASK_RATIO,
                 loss_weights: Sequence[float] = DEFAULT_LOSS_WEIGHTS, decoder_depth: int = 4,
                 mlp_ratio: float = 4.0, drop_path: float = 0.2) -> None:
        super().__init__()
        check_backbone(backbone)
        for name, ratio in (("agent", agent_mask_ratio), ("lane", lane_mask_ratio)):
            if not 0.0 <= ratio < 1.0:
                raise ValueError(f"the {name} mask ratio must be in [0, 1), got {ratio}")
        if len(loss_weights) != 3:
            raise ValueError(f"three loss weights (future, history, lane), got {list(loss_weights)}")
        assert isinstance(backbone, MaskedTokenBackbone)
        backbone.enable_future_tokens()
        self.backbone = backbone
        self.agent_mask_ratio, self.lane_mask_ratio = float(agent_mask_ratio), float(lane_mask_ratio)
        self.loss_weights = tuple(float(w) for w in loss_weights)
        pointers = {v.data_ptr() for v in backbone.token_state_dict().values() if v.numel()}
        for p in backbone.parameters():
            if p.data_ptr() not in pointers:
                p.requires_grad_(False)
        spec = backbone.token_spec()
        dim = spec.dim
        self.decoder_embed = nn.Linear(dim, dim)
        self.decoder_pos_embed = nn.Sequential(nn.Linear(4, dim), nn.GELU(), nn.Linear(dim, dim))
        rates = torch.linspace(0, drop_path, decoder_depth).tolist()
        self.decoder_blocks = nn.ModuleList(TransformerBlock(dim, spec.num_heads, mlp_ratio, r) for r in rates)
        self.decoder_norm = nn.LayerNorm(dim)
        self.mask_tokens = nn.ParameterDict({g: nn.Parameter(torch.empty(dim)) for g in GROUPS})
        self.heads = nn.ModuleDict({g: nn.Linear(dim, spec.target_points[g] * 2) for g in GROUPS})
        self.target_points = dict(spec.target_points)
        for module in (self.decoder_embed, self.decoder_pos_embed, self.decoder_blocks, self.heads):
            for sub in module.modules():
                if isinstance(sub, nn.Linear):
                    nn.init.xavier_uniform_(sub.weight)
                    nn.init.zeros_(sub.bias)
        for token in self.mask_tokens.values():
            nn.init.normal_(token, std=0.02)

    def visible(self, tokens: Tokens) -> dict[str, torch.Tensor]:
        """Which tokens the encoder sees this step (masking.py)."""
        history, future = complementary_agent_mask(tokens.valid["history"], tokens.valid["future"],
                                                   tokens.scene["history"], tokens.num_scenes, self.agent_mask_ratio)
        lanes = lane_mask(tokens.valid["lane"], tokens.scene["lane"], tokens.num_scenes, self.lane_mask_ratio)
        return {"history": history, "future": future, "lane": lanes}

    def decode(self, tokens: Tokens, encoded: Tokens, visible: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per group, the reconstruction of every token [n_g, points, 2] (rows not valid are zero)."""
        rows = {g: torch.nonzero(tokens.valid[g]).squeeze(1) for g in GROUPS}
        parts, scenes = [], []
        for g in GROUPS:
            shown = visible[g].index_select(0, rows[g])[:, None]
            embedded = self.decoder_embed(encoded.values[g].index_select(0, rows[g]))
            x = torch.where(shown, embedded, self.mask_tokens[g].expand_as(embedded))
            parts.append(x + self.decoder_pos_embed(tokens.pose[g].index_select(0, rows[g])))
            scenes.append(tokens.scene[g].index_select(0, rows[g]))
        layout = SceneLayout(torch.cat(scenes), tokens.num_scenes)
        x, padding = layout.pack(torch.cat(parts)), layout.padding_mask()
        for block in self.decoder_blocks:
            x = block(x, key_padding_mask=padding)
        decoded = layout.unpack(self.decoder_norm(x))
        out, start = {}, 0
        for g in GROUPS:
            n, points = rows[g].numel(), self.target_points[g]
            values = self.heads[g](decoded[start:start + n]).view(n, points, 2)
            out[g] = values.new_zeros(tokens.valid[g].shape[0], points, 2).index_copy(0, rows[g], values)
            start += n
        return out

    def forward(self, batch: Any, visible: dict[str, torch.Tensor] | None = None,
                scene_source: torch.Tensor | None = None, num_sources: int = 0) -> dict[str, torch.Tensor]:
        """"loss" (with graph) and the detached "future_loss", "history_loss", "lane_loss", "num_agents".
        `visible`: the tokens to show per group (default: drawn by `visible`, as training does; given, e.g. the
        official masking of a golden scene). `scene_source` / `num_sources`: each scene's source dataset code, for
        the losses per source (runtime/per_source.py)."""
        backbone = self.backbone
        assert isinstance(backbone, MaskedTokenBackbone)
        tokens = backbone.tokens(batch)
        if visible is None:
            visible = self.visible(tokens)
        encoded = backbone.encode_tokens(tokens.only(visible))
        reconstruction = self.decode(tokens, encoded, visible)
        targets = backbone.token_targets(batch)
        hidden = {g: tokens.valid[g] & ~visible[g] for g in GROUPS}
        terms = {g: _reconstruction(reconstruction[g], targets[g][0], hidden[g], targets[g][1],
                                    "mse" if g == "lane" else "l1") for g in GROUPS}
        w_future, w_history, w_lane = self.loss_weights
        keep_in_graph = sum(v.sum() for v in tokens.values.values()) + sum(t.sum() for t in self.mask_tokens.values())
        loss = w_future * terms["future"] + w_history * terms["history"] + w_lane * terms["lane"] + 0.0 * keep_in_graph
        by_source: dict[str, torch.Tensor] = {}
        if scene_source is not None:  # the losses per source dataset of the scenes (runtime/per_source.py)
            rows = {f"{g}_loss": (*_errors_by_row(reconstruction[g], targets[g][0], hidden[g], targets[g][1],
                                                  "mse" if g == "lane" else "l1"),
                                  scene_source[tokens.scene[g]]) for g in GROUPS}
            weights = {"future_loss": w_future, "history_loss": w_history, "lane_loss": w_lane}
            by_source = _per_source(rows, weights, scene_source, num_sources)
        return {"loss": loss, "future_loss": terms["future"].detach(), "history_loss": terms["history"].detach(),
                "lane_loss": terms["lane"].detach(),
                "num_agents": torch.tensor(int(tokens.valid["history"].sum()), device=loss.device), **by_source}

    def encoder_state_dict(self) -> dict[str, torch.Tensor]:
        """The backbone's encoder weights to fine-tune from (an MAE has one branch)."""
        return {k: v.detach().clone() for k, v in self.backbone.encoder_state_dict().items()}
