"""HPNet (Tang et al., CVPR 2024) as a Backbone (../base.py), written from the paper and the official code's facts.

HPNet predicts at every history step, not only at the current one: a prediction token per (agent, step, mode)
starts from a learnt mode token, reads its agent's trajectory up to that step and the lanes around it, then
attends to the other agents (same step), to the predictions it made at earlier steps (historical prediction
attention) and to its other modes; an MLP proposes a trajectory. The refinement stage repeats this with tokens
embedded from each proposal and posed at its midpoint, adds a correction, and scores the modes. The prediction at
the current step is the model's output; every earlier step's prediction is supervised too (loss.py).

Pieces: features.py (Scenario → sample → batch), lanes.py (crop and lane graph), map_encoder.py, edges.py (token
graphs and relations), attention.py, stages.py; __init__.py registers the presets and recipes.

Encoder (`encode`, what pre-training transfers): map encoder, mode tokens, trajectory and relation embeddings and
the proposal stage; its output is the proposal stage's prediction token at the current step (the embedding the
trajectory decoder reads there), averaged over the modes. SmartPretrain pre-trains HPNet with one mode
(`num_modes=1`, the family's pre-training option: registry.py), where this is the agent's single token; fine-tuning
builds K = 6 and `load_encoder_state_dict` tiles the pre-trained token to all six. The official AV1 configuration
(D 128, 8 heads, 2 rounds, 4 hops, H 20, F 30, K 6) has 4,069,881 parameters; these modules have the same
shapes except that every relation MLP reads each angle as its cosine and sine (edges.py says why): 4,071,673.

`parity="official"` (`--model-option parity=official`; parity.py) turns every documented deviation off at once:
the official relation features (raw angles, edges.official_relation; then `hpnet` has exactly the official
4,069,881 parameters and the official state dict maps 1:1, official.py) and the official data rules of
features.py (agent order, step heading, lane crop), and the official loss rows (loss.py: the mode classification
also over rows without an observed target, label 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.base import AgentIndex, Backbone, Prediction
from smartpretrain.train.backbones.hpnet.edges import Edges, Poses, proposal_edges, refinement_edges, relation_of
from smartpretrain.train.backbones.hpnet.features import LABEL_FIELDS, HPNetBatch, HPNetSample, collate, featurize
from smartpretrain.train.backbones.hpnet.loss import hpnet_loss, predicted_steps
from smartpretrain.train.backbones.hpnet.map_encoder import MapEncoder
from smartpretrain.train.backbones.hpnet.mlp import TwoLayerMLP
from smartpretrain.train.backbones.hpnet.stages import ContextAttention, TripleAttention
from smartpretrain.train.backbones.layers.init import init_weights
from smartpretrain.train.backbones.parity import DEFAULT_PARITY, check_parity
from torch import nn

ENCODER_PREFIXES = ("map_encoder.", "mode_tokens.", "motion_embed.", "lane_relation_embed.",
                    "track_relation_embed.", "history_relation_embed.", "agent_relation_embed.",
                    "proposal_context.", "proposal_attention.")
MODE_TOKENS = "mode_tokens.weight"


@dataclass
class HPNetPrediction(Prediction):
    """The prediction at the current step (the Backbone's contract) plus every history step's, for the loss:
    `proposal` / `refined` [N, H, K, F, 2] in the scene frame, `step_logits` [N, H, K]."""

    proposal: torch.Tensor | None = None
    refined: torch.Tensor | None = None
    step_logits: torch.Tensor | None = None


def to_scene(local: torch.Tensor, xy: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Trajectories [..., F, 2] in frames (xy [..., 2], heading [...]) → scene frame."""
    cos, sin = heading.cos()[..., None], heading.sin()[..., None]
    x, y = local[..., 0], local[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1) + xy[..., None, :]


def to_local(scene: torch.Tensor, xy: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Scene-frame trajectories [..., F, 2] → frames (xy [..., 2], heading [...])."""
    cos, sin = heading.cos()[..., None], heading.sin()[..., None]
    d = scene - xy[..., None, :]
    return torch.stack([cos * d[..., 0] + sin * d[..., 1], cos * d[..., 1] - sin * d[..., 0]], dim=-1)


class HPNet(Backbone):
    """HPNet as a Backbone (module doc)."""

    label_fields = LABEL_FIELDS

    def __init__(
        self,
        embed_dim: int = 128,
        history_steps: int = 20,
        future_steps: int = 30,
        num_modes: int = 6,
        num_heads: int = 8,
        dropout: float = 0.1,
        num_attn_layers: int = 2,
        num_hops: int = 4,
        pos_duration: int = 20,
        pred_duration: int = 20,
        a2a_radius: float = 50.0,
        l2a_radius: float = 50.0,
        map_radius: float = 50.0,
        num_visible_steps: int = 2,
        parity: str = DEFAULT_PARITY,
    ) -> None:
        super().__init__(history_steps=history_steps, future_steps=future_steps, num_modes=num_modes,
                         embed_dim=embed_dim)
        if future_steps < 2:
            raise ValueError("HPNet anchors its refinement at the middle of the proposal: future_steps >= 2")
        self.num_hops, self.pos_duration, self.pred_duration = num_hops, pos_duration, pred_duration
        self.a2a_radius, self.l2a_radius, self.map_radius = a2a_radius, l2a_radius, map_radius
        self.num_visible_steps = num_visible_steps
        self.parity = check_parity(parity, "hpnet")
        self.relate, relation_dim = relation_of(self.parity)
        dim = embed_dim
        self.map_encoder = MapEncoder(dim, num_heads, dropout, self.parity)
        self.mode_tokens = nn.Embedding(num_modes, dim)
        self.motion_embed = TwoLayerMLP(1, dim, dim)
        self.lane_relation_embed = TwoLayerMLP(relation_dim, dim, dim)
        self.track_relation_embed = TwoLayerMLP(relation_dim + 1, dim, dim)  # + the step interval
        self.history_relation_embed = TwoLayerMLP(relation_dim + 1, dim, dim)
        self.agent_relation_embed = TwoLayerMLP(relation_dim, dim, dim)
        self.mode_relation_embed = TwoLayerMLP(relation_dim, dim, dim)  # only the refinement stage relates modes
        self.proposal_context = ContextAttention(dim, num_heads, dropout)
        self.proposal_attention = TripleAttention(dim, num_heads, dropout, num_attn_layers, mode_relation=False)
        self.proposal_head = TwoLayerMLP(dim, dim, future_steps * 2)
        self.anchor_embed = TwoLayerMLP(future_steps * 2, dim, dim)
        self.refine_context = ContextAttention(dim, num_heads, dropout)
        self.refine_attention = TripleAttention(dim, num_heads, dropout, num_attn_layers, mode_relation=True)
        self.refine_head = TwoLayerMLP(dim, dim, future_steps * 2)
        self.prob_head = TwoLayerMLP(dim, dim, 1)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The official initialisation: Xavier-uniform linears, zero biases, unit LayerNorms, embeddings
        ~ N(0, 0.02²)."""
        self.apply(init_weights)
        nn.init.normal_(self.mode_tokens.weight, mean=0.0, std=0.02)

    # --- data ----------------------------------------------------------------------------------------------

    def featurize(self, scenario: Scenario) -> HPNetSample:
        """Scenario → HPNetSample (decisions in features.py's module doc)."""
        return featurize(scenario, self.history_steps, self.future_steps, self.map_radius, self.num_hops, self.parity)

    def collate(self, samples: Sequence[HPNetSample]) -> HPNetBatch:
        """Samples → one flat batch (no CUDA, no globals: safe in DataLoader workers)."""
        return collate(samples)

    def to_device(self, batch: HPNetBatch, device: torch.device) -> HPNetBatch:
        return batch.to(device)

    def agent_index(self, batch: HPNetBatch) -> AgentIndex:
        """Row i = agent track_id[i] of scene agent_batch[i]; pose = its position and heading at the last
        observed step (the current step's prediction frame)."""
        return AgentIndex(scene=batch.agent_batch, track_id=list(batch.track_id), origin=batch.origin,
                          heading=batch.heading)

    def has_labels(self, batch: HPNetBatch) -> torch.Tensor:
        """Agents whose prediction at the current step is trained: a valid future step and the last
        `num_visible_steps` history steps observed (the official predict mask). The loss also trains the
        predictions made at earlier history steps (loss.py)."""
        return batch.y_valid.any(dim=-1) & predicted_steps(batch.valid, self.num_visible_steps)[:, -1]

    def targets(self, batch: HPNetBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Future [N, F, 2] in each agent's frame and its validity [N, F]."""
        return batch.y, batch.y_valid

    # --- model ---------------------------------------------------------------------------------------------

    def _lanes(self, batch: HPNetBatch) -> tuple[torch.Tensor, Poses]:
        lanes = self.map_encoder(batch)
        poses = Poses(batch.lane_position, batch.lane_heading,
                      torch.ones_like(batch.lane_heading, dtype=torch.bool), batch.lane_batch)
        return lanes, poses

    def _proposal_tokens(self, batch: HPNetBatch, tracks: torch.Tensor, lanes: torch.Tensor,
                         lane_poses: Poses) -> torch.Tensor:
        """Prediction tokens of the proposal stage [N·H·K, D] (row (n·H + s)·K + k)."""
        n, steps = batch.valid.shape
        edges = proposal_edges(batch.positions, batch.step_heading, batch.valid, batch.agent_batch,
                               batch.num_scenes, lane_poses, self.num_modes, self.pos_duration, self.pred_duration,
                               self.a2a_radius, self.l2a_radius, self.relate)
        tokens = self.mode_tokens.weight.repeat(n * steps, 1)
        return self._stage(self.proposal_context, self.proposal_attention, tokens, tracks, lanes, edges, None)

    def _stage(self, context: ContextAttention, attention: TripleAttention, tokens: torch.Tensor,
               tracks: torch.Tensor, lanes: torch.Tensor, edges: dict[str, Edges],
               mode_embed: nn.Module | None) -> torch.Tensor:
        track, lane, agent, history, mode = (edges[k] for k in ("track", "lane", "agent", "history", "mode"))
        tokens = context(tokens, tracks, lanes, track, self.track_relation_embed(track.attr), lane,
                         self.lane_relation_embed(lane.attr))
        mode_attr = mode_embed(mode.attr) if mode_embed is not None else None
        return attention(tokens, agent, self.agent_relation_embed(agent.attr), history,
                         self.history_relation_embed(history.attr), mode, mode_attr)

    def _tracks(self, batch: HPNetBatch) -> torch.Tensor:
        return self.motion_embed(batch.motion_length.reshape(-1, 1))

    def encode(self, batch: HPNetBatch) -> torch.Tensor:
        """The proposal stage's prediction tokens at the current step, averaged over the modes: [N, D]. Reads
        `batch` only."""
        lanes, lane_poses = self._lanes(batch)
        tokens = self._proposal_tokens(batch, self._tracks(batch), lanes, lane_poses)
        n, steps = batch.valid.shape
        return tokens.view(n, steps, self.num_modes, -1)[:, -1].mean(dim=1)

    def forward(self, batch: HPNetBatch) -> HPNetPrediction:
        """Both stages at every history step; the current step's refined modes in each agent's frame."""
        n, steps = batch.valid.shape
        k, f = self.num_modes, self.future_steps
        tracks = self._tracks(batch)
        lanes, lane_poses = self._lanes(batch)
        tokens = self._proposal_tokens(batch, tracks, lanes, lane_poses)
        local = self.proposal_head(tokens).view(n, steps, k, f, 2)
        step_xy = batch.positions[:, :, None, :].expand(-1, -1, k, -1)
        step_yaw = batch.step_heading[:, :, None].expand(-1, -1, k)
        proposal = to_scene(local, step_xy, step_yaw)  # [N, H, K, F, 2]

        anchor = proposal.detach()  # the refinement does not train the proposal (as the official)
        anchor_xy = anchor[..., f // 2, :]
        direction = anchor[..., f // 2, :] - anchor[..., f // 2 - 1, :]
        anchor_yaw = torch.atan2(direction[..., 1], direction[..., 0])
        anchor_local = to_local(anchor, anchor_xy, anchor_yaw)
        edges = refinement_edges(batch.positions, batch.step_heading, batch.valid, batch.agent_batch,
                                 batch.num_scenes, lane_poses, anchor_xy, anchor_yaw, f // 2, self.pos_duration,
                                 self.pred_duration, self.a2a_radius, self.l2a_radius, self.relate)
        refine = self.anchor_embed(anchor_local.reshape(-1, f * 2))
        refine = self._stage(self.refine_context, self.refine_attention, refine, tracks, lanes, edges,
                             self.mode_relation_embed)
        offset = self.refine_head(refine).view(n, steps, k, f, 2)
        refined = to_scene(anchor_local + offset, anchor_xy, anchor_yaw)
        step_logits = self.prob_head(refine.detach()).view(n, steps, k)  # scores do not train the tokens
        current = to_local(refined[:, -1], batch.origin[:, None, :].expand(-1, k, -1),
                           batch.heading[:, None].expand(-1, k))
        return HPNetPrediction(trajectories=current, logits=step_logits[:, -1], proposal=proposal, refined=refined,
                               step_logits=step_logits)

    def loss(self, batch: HPNetBatch, prediction: Prediction) -> torch.Tensor:
        """HPNet's objective over the predictions of every history step (loss.py)."""
        if not isinstance(prediction, HPNetPrediction) or prediction.proposal is None:
            raise ValueError("HPNet's loss needs the per-step predictions of HPNet.forward")
        return hpnet_loss(batch, prediction.proposal, prediction.refined, prediction.step_logits,
                          self.num_visible_steps, official_rows=self.parity == "official")

    def encoder_state_dict(self) -> dict[str, torch.Tensor]:
        """Map encoder, mode tokens, embeddings and the proposal stage (everything `encode` uses)."""
        return {k: v for k, v in self.state_dict().items() if k.startswith(ENCODER_PREFIXES)}

    def load_encoder_state_dict(self, weights: dict[str, torch.Tensor]) -> tuple[list[str], list[str]]:
        """As the Backbone's, except that mode tokens pre-trained with K = 1 are tiled to this model's K (every
        mode starts from the pre-trained token; winner-takes-all training and dropout then set them apart)."""
        tokens = weights.get(MODE_TOKENS)
        if tokens is not None and tokens.shape[0] == 1 and self.num_modes > 1:
            weights = {**weights, MODE_TOKENS: tokens.expand(self.num_modes, -1).clone()}
        return super().load_encoder_state_dict(weights)
