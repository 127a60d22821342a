"""HiVT's networks (Zhou et al., CVPR 2022), written from the paper and the official layer configuration.

Local encoder: at every history step, each agent attends to its neighbours within the local radius, everything
expressed in the centre agent's frame; a temporal transformer (causal, learnable cls token) summarises the H
steps; the agent then attends to lane segments within the radius. Global interactor: transformer layers over the
agent pairs of a scene, keyed by their relative pose. Decoder: per mode, an MLP gives a Laplace trajectory (loc,
scale) and a mode logit. Each attention block is pre-norm with a gated residual update, as in the official code.

Because every input of the local encoder is in the centre agent's frame and the global interactor sees only
relative poses, the embeddings are invariant to rotating and translating the whole scene.

Shared blocks (gated graph attention, input embeddings, radius graphs) are in ../layers/. Tensors use the
layout of features.HiVTBatch; the agent frame of row n is (origin[n], heading[n]).
"""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.hivt.features import HiVTBatch
from smartpretrain.train.backbones.layers.attention import GatedGraphAttention
from smartpretrain.train.backbones.layers.embeddings import MultipleInputEmbedding, SingleInputEmbedding
from smartpretrain.train.backbones.layers.graph import complete_graph, radius, radius_graph, take
from smartpretrain.train.frames import rotate_to_frame
from torch import nn
from torch.nn import functional as F


class AgentAgentAttention(GatedGraphAttention):
    """One history step of every agent: its own motion, then attention over neighbours in its frame."""

    def __init__(self, history_steps: int, node_dim: int, edge_dim: int, dim: int, num_heads: int,
                 dropout: float) -> None:
        super().__init__(dim, num_heads, dropout)
        self.center_embed = SingleInputEmbedding(node_dim, dim)
        self.nbr_embed = MultipleInputEmbedding([node_dim, edge_dim], dim)
        self.lin_q = nn.Linear(dim, dim)
        self.lin_k = nn.Linear(dim, dim)
        self.lin_v = nn.Linear(dim, dim)
        self.bos_token = nn.Parameter(torch.empty(history_steps, dim))

    def forward(self, x: torch.Tensor, positions: torch.Tensor, valid: torch.Tensor, bos: torch.Tensor,
                cos: torch.Tensor, sin: torch.Tensor, group: torch.Tensor, num_groups: int,
                radius_m: float, max_group_size: int | None = None) -> torch.Tensor:
        """All steps at once: inputs [N, H, ...], `group` [N] scene ids < num_groups → embeddings [H, N, D].
        `max_group_size`: the most agents of one scene, when the host knows it (graph.radius)."""
        n, steps = x.shape[:2]
        # Node (t, agent) has flat id t*N + agent; a step of a scene is one radius-graph group.
        x_t = x.transpose(0, 1).reshape(-1, 2)
        pos_t = positions.transpose(0, 1).reshape(-1, 2)
        cos_t, sin_t = cos.repeat(steps), sin.repeat(steps)
        groups = (torch.arange(steps, device=x.device).repeat_interleave(n) * num_groups + group.repeat(steps))
        src, dst = radius_graph(pos_t, radius_m, groups, mask=valid.transpose(0, 1).reshape(-1),
                                num_groups=steps * num_groups, max_size=max_group_size)
        centre = self.center_embed(rotate_to_frame(x_t, cos_t, sin_t))
        bos_token = self.bos_token[:steps].repeat_interleave(n, dim=0)
        centre = torch.where(bos.transpose(0, 1).reshape(-1, 1), bos_token, centre)
        c, s = take(cos_t, dst), take(sin_t, dst)
        offset = take(pos_t, src) - take(pos_t, dst)
        nbr = self.nbr_embed([rotate_to_frame(take(x_t, src), c, s), rotate_to_frame(offset, c, s)])
        normed = self.norm1(centre)
        centre = centre + self.attend(normed, take(self.lin_q(normed), dst), self.lin_k(nbr), self.lin_v(nbr), dst)
        centre = centre + self.mlp(self.norm2(centre))
        return centre.view(steps, n, -1)


class TemporalLayer(nn.Module):
    """Pre-norm transformer layer over the time axis."""

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout)
        self.linear1 = nn.Linear(dim, 4 * dim)
        self.linear2 = nn.Linear(4 * dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.dropout1(self.self_attn(h, h, h, attn_mask=mask, need_weights=False)[0])
        return x + self.dropout2(self.linear2(self.dropout(F.relu(self.linear1(self.norm2(x))))))


class TemporalEncoder(nn.Module):
    """Steps [H, N, D] → one vector per agent: unobserved steps become a learnt padding token, a cls token is
    appended, and causal attention lets the cls token read the whole history."""

    def __init__(self, history_steps: int, dim: int, num_heads: int, num_layers: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(TemporalLayer(dim, num_heads, dropout) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)
        self.padding_token = nn.Parameter(torch.empty(history_steps, 1, dim))
        self.cls_token = nn.Parameter(torch.empty(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.empty(history_steps + 1, 1, dim))

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        steps, n = x.shape[:2]
        x = torch.where(valid.t().unsqueeze(-1), x, self.padding_token)
        x = torch.cat([x, self.cls_token.expand(-1, n, -1)], dim=0) + self.pos_embed
        mask = torch.ones(steps + 1, steps + 1, dtype=torch.bool, device=x.device).triu(1)  # True = hidden
        for layer in self.layers:
            x = layer(x, mask)
        return self.norm(x)[-1]


class AgentLaneAttention(GatedGraphAttention):
    """Each agent (observed at the current step) attends to lane segments within the radius, in its frame."""

    def __init__(self, node_dim: int, edge_dim: int, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__(dim, num_heads, dropout)
        self.lane_embed = MultipleInputEmbedding([node_dim, edge_dim], dim)
        self.lin_q = nn.Linear(dim, dim)
        self.lin_k = nn.Linear(dim, dim)
        self.lin_v = nn.Linear(dim, dim)
        self.is_intersection_embed = nn.Parameter(torch.empty(2, dim))
        self.turn_direction_embed = nn.Parameter(torch.empty(3, dim))
        self.traffic_control_embed = nn.Parameter(torch.empty(2, dim))

    def forward(self, agents: torch.Tensor, batch: HiVTBatch, cos: torch.Tensor, sin: torch.Tensor,
                radius_m: float) -> torch.Tensor:
        src, dst = radius(batch.lane_positions, batch.origin, radius_m, batch.lane_batch, batch.agent_batch,
                          dst_mask=batch.current_valid, num_groups=batch.num_scenes,
                          src_max_size=batch.max_lanes_per_scene, dst_max_size=batch.max_agents_per_scene)
        c, s = take(cos, dst), take(sin, dst)
        # The three categorical embeddings summed once per segment, then gathered per edge.
        kind = (take(self.is_intersection_embed, batch.lane_is_intersection)
                + take(self.turn_direction_embed, batch.lane_turn_direction)
                + take(self.traffic_control_embed, batch.lane_traffic_control))
        offset = take(batch.lane_positions, src) - take(batch.origin, dst)
        lane = self.lane_embed([rotate_to_frame(take(batch.lane_vectors, src), c, s), rotate_to_frame(offset, c, s)],
                               [take(kind, src)])
        normed = self.norm1(agents)
        agents = agents + self.attend(normed, take(self.lin_q(normed), dst), self.lin_k(lane), self.lin_v(lane), dst)
        return agents + self.mlp(self.norm2(agents))


class LocalEncoder(nn.Module):
    """Agent-agent attention per step → temporal transformer → agent-lane attention: [N, D]."""

    def __init__(self, history_steps: int, dim: int, num_heads: int, dropout: float, num_temporal_layers: int,
                 local_radius: float, node_dim: int = 2, edge_dim: int = 2) -> None:
        super().__init__()
        self.local_radius = local_radius
        self.aa_encoder = AgentAgentAttention(history_steps, node_dim, edge_dim, dim, num_heads, dropout)
        self.temporal_encoder = TemporalEncoder(history_steps, dim, num_heads, num_temporal_layers, dropout)
        self.al_encoder = AgentLaneAttention(node_dim, edge_dim, dim, num_heads, dropout)

    def forward(self, batch: HiVTBatch, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        steps = self.aa_encoder(batch.x, batch.positions, batch.valid, batch.bos, cos, sin, batch.agent_batch,
                                batch.num_scenes, self.local_radius, batch.max_agents_per_scene)
        agents = self.temporal_encoder(steps, batch.valid)
        return self.al_encoder(agents, batch, cos, sin, self.local_radius)


class GlobalInteractorLayer(GatedGraphAttention):
    """Attention over the other agents of the scene; keys and values add node and relative-pose terms."""

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__(dim, num_heads, dropout)
        self.lin_q_node = nn.Linear(dim, dim)
        self.lin_k_node = nn.Linear(dim, dim)
        self.lin_k_edge = nn.Linear(dim, dim)
        self.lin_v_node = nn.Linear(dim, dim)
        self.lin_v_edge = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        normed = self.norm1(x)
        key = take(self.lin_k_node(normed), src) + self.lin_k_edge(rel)
        value = take(self.lin_v_node(normed), src) + self.lin_v_edge(rel)
        x = x + self.attend(normed, take(self.lin_q_node(normed), dst), key, value, dst)
        return x + self.mlp(self.norm2(x))


class GlobalInteractor(nn.Module):
    """Scene-level interaction among agents observed at the current step: [N, D] → [N, D] (no mode split)."""

    def __init__(self, dim: int, num_heads: int, num_layers: int, dropout: float, edge_dim: int = 2) -> None:
        super().__init__()
        self.rel_embed = MultipleInputEmbedding([edge_dim, edge_dim], dim)
        self.layers = nn.ModuleList(GlobalInteractorLayer(dim, num_heads, dropout) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, local: torch.Tensor, batch: HiVTBatch, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        src, dst = complete_graph(batch.agent_batch, mask=batch.current_valid, num_groups=batch.num_scenes,
                                  max_size=batch.max_agents_per_scene)
        rel_pos = rotate_to_frame(take(batch.origin, src) - take(batch.origin, dst), take(cos, dst), take(sin, dst))
        rel_theta = take(batch.heading, src) - take(batch.heading, dst)
        rel = self.rel_embed([rel_pos, torch.stack([rel_theta.cos(), rel_theta.sin()], dim=-1)])
        x = local
        for layer in self.layers:
            x = layer(x, src, dst, rel)
        return self.norm(x)


class MLPDecoder(nn.Module):
    """Global and local agent embeddings → K Laplace trajectories [N, K, F, 2] (loc, scale) and mode logits [N, K].

    As the official decoder: the global embedding is projected to one vector per mode (the multi-modal
    projection, officially the global interactor's last linear, lives here so that `encode`'s output is one
    vector per agent), and each mode's vector is read next to the agent's local-encoder embedding.
    """

    def __init__(self, dim: int, future_steps: int, num_modes: int, min_scale: float = 1e-3) -> None:
        super().__init__()
        self.dim, self.future_steps, self.num_modes, self.min_scale = dim, future_steps, num_modes, min_scale
        self.multihead_proj = nn.Linear(dim, num_modes * dim)
        self.aggr_embed = nn.Sequential(nn.Linear(2 * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True))
        self.loc = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                 nn.Linear(dim, future_steps * 2))
        self.scale = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                   nn.Linear(dim, future_steps * 2))
        self.pi = nn.Sequential(nn.Linear(2 * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
                                nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, 1))

    def forward(self, global_embedding: torch.Tensor, local_embedding: torch.Tensor,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n = global_embedding.shape[0]
        modes = self.multihead_proj(global_embedding).view(n, self.num_modes, self.dim)
        agent = local_embedding.unsqueeze(1).expand(-1, self.num_modes, -1)
        logits = self.pi(torch.cat([agent, modes], dim=-1)).squeeze(-1)
        hidden = self.aggr_embed(torch.cat([modes, agent], dim=-1))
        loc = self.loc(hidden).view(n, self.num_modes, self.future_steps, 2)
        scale = F.elu(self.scale(hidden)).view(n, self.num_modes, self.future_steps, 2) + 1.0 + self.min_scale
        return loc, scale, logits
