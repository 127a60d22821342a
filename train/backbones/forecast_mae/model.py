"""Forecast-MAE (Cheng et al., ICCV 2023) as a Backbone (../base.py) and a MaskedTokenBackbone for its own MAE
pre-training (train/mae/).

Pieces: features.py (Scenario → sample → batch, the focal frame), lanes.py (lane pieces), agent_embedding.py and
neighborhood_attention.py (the history encoder), lane_embedding.py (PointNet), decoder.py (forecasting heads), the
transformer block in ../layers/. Layer shapes and sizes are the official code's (jchengai/forecast-mae): agent
tokens from the history (position differences, speed differences, valid flags; 4 channels) through the
neighbourhood-attention encoder, lane tokens from the PointNet over (point - centre, valid), a learnt type
embedding per agent class and one for lanes, a position embedding MLP over (centre, cos, sin), 4 pre-norm
transformer blocks (dim 128, 8 heads, MLP ratio 4, stochastic depth 0 → 0.2) and a LayerNorm; the multimodal
decoder on the focal agent's token, the dense predictor on every other agent's. The AV2 preset (H = 50, F = 60,
K = 6) counts 1,923,357 parameters, as the official model.

`encode` = the agent tokens after the blocks and the norm: what fine-tuning transfers and the SSL embedding.
`forward` gives every agent K trajectories in its Prediction frame (origin = the agent's last observed history
position, x along the focal heading; agent_index names it): the focal agent the decoder's K modes and logits,
every other agent the dense predictor's single trajectory as mode 0 with all probability (its other modes copy
it, with logits `OTHER_MODE_LOGIT` below mode 0's).
Loss (the official one): for the focal agent, the mode with the least summed L2 error is the winner, SmoothL1 on
it plus the cross entropy of the logits against it; SmoothL1 of the dense prediction for every other agent with a
future (`future_ok`); all three means over valid (step, coordinate) entries (the official code assumes a fully
observed focal future, which AV2 guarantees), summed.
Gradient clipping at norm 5 (the official trainer's, for fine-tuning and MAE pre-training alike) is in the
family's recipes (__init__.py), whatever the parity. BatchNorm statistics of the lane encoder are over real lanes
only (the official padded batch includes empty lanes; eval mode, which the golden tests compare, uses the stored
statistics either way).

`parity="official"` (`--model-option parity=official`; parity.py): the official extractor's data rules
(features.py: agents observed at the current step, the 5 m agent-to-lane filter, the focal agent first, no future
for the types the official does not train, lanes as the midpoint of their two boundaries without cutting, av2's
lane preselection). The network is the official one under both (1,923,357 parameters); official.py maps the
official checkpoints onto it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.base import AgentIndex, Backbone, MaskedTokenBackbone, Prediction, Tokens, TokenSpec
from smartpretrain.train.backbones.forecast_mae.agent_embedding import AgentEmbedding
from smartpretrain.train.backbones.forecast_mae.decoder import MultimodalDecoder, dense_predictor
from smartpretrain.train.backbones.forecast_mae.features import (
    LABEL_FIELDS,
    NUM_AGENT_CLASSES,
    ForecastMAEBatch,
    ForecastMAESample,
    collate,
    featurize,
)
from smartpretrain.train.backbones.forecast_mae.lane_embedding import LaneEmbedding
from smartpretrain.train.backbones.layers.scene_tokens import SceneLayout
from smartpretrain.train.backbones.layers.transformer import TransformerBlock
from smartpretrain.train.backbones.parity import DEFAULT_PARITY, check_parity
from torch import nn
from torch.nn import functional as F

HEAD_PREFIXES = ("decoder.", "dense_predictor.")
FUTURE_PREFIX = "future_embed."
OTHER_MODE_LOGIT = -30.0  # a non-focal agent's copies of its single trajectory: probability ~1e-13 each
TOKEN_GROUPS = ("history", "future", "lane")


def init_weights(module: nn.Module) -> None:
    """The official initialisation: Xavier-uniform linears with zero bias, unit LayerNorms (convolutions, the
    attention in-projection and BatchNorms keep torch's defaults)."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def _pose(center: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    return torch.cat([center, angle.cos()[:, None], angle.sin()[:, None]], dim=-1)


class ForecastMAE(Backbone, MaskedTokenBackbone):
    """Forecast-MAE's forecasting model (module docstring)."""

    label_fields = LABEL_FIELDS

    def __init__(self, embed_dim: int = 128, history_steps: int = 50, future_steps: int = 60, num_modes: int = 6,
                 num_heads: int = 8, encoder_depth: int = 4, mlp_ratio: float = 4.0, drop_path: float = 0.2,
                 radius: float = 150.0, lane_points: int = 20, lane_piece_m: float = 30.0,
                 lane_hidden: Sequence[int] = (128, 256), parity: str = DEFAULT_PARITY) -> None:
        super().__init__(history_steps=history_steps, future_steps=future_steps, num_modes=num_modes,
                         embed_dim=embed_dim)
        if embed_dim % 4 or embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} must be divisible by 4 and by num_heads {num_heads}")
        if lane_points < 2:
            raise ValueError(f"lane_points must be >= 2, got {lane_points}")
        self.parity = check_parity(parity, "forecast_mae")
        self.num_heads, self.drop_path, self.radius = num_heads, drop_path, radius
        self.lane_points, self.lane_piece_m = lane_points, lane_piece_m
        self.hist_embed = AgentEmbedding(4, embed_dim // 4, drop_path)
        self.lane_embed = LaneEmbedding(3, embed_dim, (int(lane_hidden[0]), int(lane_hidden[1])))
        self.pos_embed = nn.Sequential(nn.Linear(4, embed_dim), nn.GELU(), nn.Linear(embed_dim, embed_dim))
        rates = torch.linspace(0, drop_path, encoder_depth).tolist()
        self.blocks = nn.ModuleList(TransformerBlock(embed_dim, num_heads, mlp_ratio, rate) for rate in rates)
        self.norm = nn.LayerNorm(embed_dim)
        self.actor_type_embed = nn.Parameter(torch.empty(NUM_AGENT_CLASSES, embed_dim))
        self.lane_type_embed = nn.Parameter(torch.empty(embed_dim))
        self.decoder = MultimodalDecoder(embed_dim, future_steps, num_modes)
        self.dense_predictor = dense_predictor(embed_dim, future_steps)
        self.future_embed: AgentEmbedding | None = None
        self.apply(init_weights)
        nn.init.normal_(self.actor_type_embed, std=0.02)
        nn.init.normal_(self.lane_type_embed, std=0.02)

    # --- data ----------------------------------------------------------------------------------------------

    def featurize(self, scenario: Scenario) -> ForecastMAESample:
        """Scenario → sample in the focal frame (features.py's module doc)."""
        return featurize(scenario, self.history_steps, self.future_steps, self.radius, self.lane_points,
                         self.lane_piece_m, self.parity)

    def collate(self, samples: Sequence[ForecastMAESample]) -> ForecastMAEBatch:
        return collate(samples)

    def to_device(self, batch: ForecastMAEBatch, device: torch.device) -> ForecastMAEBatch:
        return batch.to(device)

    def agent_index(self, batch: ForecastMAEBatch) -> AgentIndex:
        """Row i = agent track_id[i] of scene agent_batch[i]; pose = its last observed history position with the
        focal heading (the frame of its Prediction and of its reconstruction target)."""
        return AgentIndex(scene=batch.agent_batch, track_id=list(batch.track_id), origin=batch.origin,
                          heading=batch.frame_heading)

    def has_labels(self, batch: ForecastMAEBatch) -> torch.Tensor:
        """The official recipe: the focal agent when it has a future, every other agent with a future of a
        trainable type (`future_ok`)."""
        return batch.future_ok

    def targets(self, batch: ForecastMAEBatch) -> tuple[torch.Tensor, torch.Tensor]:
        return batch.y, batch.y_valid

    # --- tokens ----------------------------------------------------------------------------------------------

    def token_spec(self) -> TokenSpec:
        return TokenSpec(dim=self.embed_dim, num_heads=self.num_heads,
                         target_points={"history": self.history_steps, "future": self.future_steps,
                                        "lane": self.lane_points})

    def enable_future_tokens(self) -> None:
        if self.future_embed is None:
            self.future_embed = AgentEmbedding(3, self.embed_dim // 4, self.drop_path).to(self.norm.weight.device)
            self.future_embed.apply(init_weights)

    def tokens(self, batch: ForecastMAEBatch) -> Tokens:
        """History (and, once enabled, future) tokens per agent, lane tokens per lane piece; each with its type
        and position embedding added, as the official models do before their blocks."""
        agent_pose = _pose(batch.center, batch.angle)
        agent_extra = self.actor_type_embed[batch.agent_type] + self.pos_embed(agent_pose)
        history_in = torch.cat([batch.x, batch.speed_diff[..., None], batch.valid[..., None].float()], dim=-1)
        values = {"history": self.hist_embed(history_in.transpose(1, 2)) + agent_extra}
        scene = {"history": batch.agent_batch}
        valid = {"history": torch.ones_like(batch.focal)}
        pose = {"history": agent_pose}
        if self.future_embed is not None:
            future_in = torch.cat([batch.y, batch.y_valid[..., None].float()], dim=-1)
            values["future"] = self.future_embed(future_in.transpose(1, 2)) + agent_extra
            scene["future"], valid["future"], pose["future"] = batch.agent_batch, batch.future_ok, agent_pose
        lane_pose = _pose(batch.lane_center, batch.lane_angle)
        if batch.lane_points.shape[0]:
            lane_in = torch.cat([batch.lane_points - batch.lane_center[:, None],
                                 batch.lane_point_valid[..., None].float()], dim=-1)
            lane_values = self.lane_embed(lane_in) + self.lane_type_embed + self.pos_embed(lane_pose)
        else:
            lane_values = batch.lane_points.new_zeros(0, self.embed_dim)
        values["lane"], scene["lane"] = lane_values, batch.lane_batch
        valid["lane"], pose["lane"] = torch.ones_like(batch.lane_batch, dtype=torch.bool), lane_pose
        return Tokens(values=values, scene=scene, valid=valid, pose=pose, num_scenes=batch.num_scenes)

    def encode_tokens(self, tokens: Tokens) -> Tokens:
        """The transformer blocks + norm over each scene's valid tokens (all groups attend to each other)."""
        groups = list(tokens.values)
        rows = {g: torch.nonzero(tokens.valid[g]).squeeze(1) for g in groups}
        flat = torch.cat([tokens.values[g].index_select(0, rows[g]) for g in groups])
        scene = torch.cat([tokens.scene[g].index_select(0, rows[g]) for g in groups])
        layout = SceneLayout(scene, tokens.num_scenes)
        x, padding = layout.pack(flat), layout.padding_mask()
        for block in self.blocks:
            x = block(x, key_padding_mask=padding)
        encoded = layout.unpack(self.norm(x))
        out, start = {}, 0
        for g in groups:
            n = rows[g].numel()
            out[g] = tokens.values[g].new_zeros(tokens.values[g].shape).index_copy(0, rows[g], encoded[start:start + n])
            start += n
        return Tokens(values=out, scene=dict(tokens.scene), valid=dict(tokens.valid), pose=dict(tokens.pose),
                      num_scenes=tokens.num_scenes)

    def token_targets(self, batch: ForecastMAEBatch) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        history = torch.where(batch.valid[..., None], batch.positions - batch.center[:, None], 0.0)
        lane = torch.where(batch.lane_point_valid[..., None], batch.lane_points - batch.lane_center[:, None], 0.0)
        return {"history": (history, batch.valid), "future": (batch.y, batch.y_valid),
                "lane": (lane, batch.lane_point_valid)}

    def token_state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items() if not k.startswith(HEAD_PREFIXES)}

    # --- model -----------------------------------------------------------------------------------------------

    def _agent_tokens(self, batch: ForecastMAEBatch) -> torch.Tensor:
        tokens = self.tokens(batch)
        tokens = tokens.only({"history": tokens.valid["history"], "lane": tokens.valid["lane"]})
        return self.encode_tokens(tokens).values["history"]

    def encode(self, batch: ForecastMAEBatch) -> torch.Tensor:
        """Agent tokens after the encoder blocks and the norm [N, D]. Reads `batch` only."""
        return self._agent_tokens(batch)

    def forward(self, batch: ForecastMAEBatch) -> Prediction:
        h = self._agent_tokens(batch)
        focal = torch.nonzero(batch.focal).squeeze(1)
        modes, logits_focal = self.decoder(h.index_select(0, focal))
        dense = self.dense_predictor(h).view(-1, 1, self.future_steps, 2)
        # Under autocast the two heads may come out in different dtypes (a linear in bf16, a norm in fp32)
        trajectories = dense.expand(-1, self.num_modes, -1, -1).index_put((focal,), modes.to(dense.dtype))
        logits = logits_focal.new_full((h.shape[0], self.num_modes), OTHER_MODE_LOGIT)
        logits[:, 0] = 0.0
        logits = logits.index_put((focal,), logits_focal)
        return Prediction(trajectories=trajectories, logits=logits)

    def loss_terms(self, batch: ForecastMAEBatch, prediction: Prediction) -> dict[str, torch.Tensor]:
        """The official objective's terms (module docstring): "reg" and "cls" of the focal agent, "others_reg" of
        the dense predictions; a term without labels in the batch is absent."""
        terms = {}
        focal = batch.focal & batch.future_ok
        mask = batch.y_valid[focal]
        if bool(focal.any()):
            modes, target = prediction.trajectories[focal], batch.y[focal]
            l2 = ((modes - target[:, None]).norm(dim=-1) * mask[:, None]).sum(dim=-1)
            best = l2.argmin(dim=-1)
            winner = modes[torch.arange(modes.shape[0], device=modes.device), best]
            terms["reg"] = F.smooth_l1_loss(winner[mask], target[mask])
            terms["cls"] = F.cross_entropy(prediction.logits[focal], best.detach())
        others = ~batch.focal & batch.future_ok
        if bool(others.any()):
            valid = batch.y_valid[others]
            terms["others_reg"] = F.smooth_l1_loss(prediction.trajectories[others, 0][valid], batch.y[others][valid])
        return terms

    def loss(self, batch: ForecastMAEBatch, prediction: Prediction) -> torch.Tensor:
        """The official objective (module docstring): the sum of `loss_terms`; zero with a graph when the batch
        has no labels."""
        total = (prediction.trajectories.sum() + prediction.logits.sum()) * 0.0
        for term in self.loss_terms(batch, prediction).values():
            total = total + term
        return total

    def encoder_state_dict(self) -> dict[str, torch.Tensor]:
        """Everything `encode` uses: embeddings, blocks, norm (not the forecasting heads, not the MAE's future
        embedding)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(HEAD_PREFIXES + (FUTURE_PREFIX,))}
