"""QCNet's DETR-style decoder (mode queries reading the encoded scene, recurrent proposal then refinement), and the
SSL decoder of the released SmartPretrain (the proposal stage of one query, its state after every recurrent step).

Each query belongs to one agent and sits at the agent's frame (its pose at the current step). It reads, through
relative encodings taken against that pose:
- t2m: the agent's own encoded states at its last `num_t2m_steps` valid history steps (time offset to now),
- pl2m: polygons within `pl2m_radius`, a2m: agents valid at the current step within `a2m_radius` (their states at
  the current step), m2m: the other queries of the same agent.
Only agents observed at the current step get edges (QCNet's test-time rule; its training rule, "has a label",
would make the output depend on the future), under parity=official too. Graphs are built once per agent and
repeated for the K queries.

Proposal: R recurrent steps; each emits ceil(F/R) steps of displacement and scale for every query (the last chunk
cut to F), summed into positions (cumsum); scales are cumsums of elu + 1, plus 0.1. Refinement: the detached
proposal is embedded step by step (Fourier embedding → GRU) into a new query, which reads the scene again and
emits an offset to the proposal, its scale (elu + 1 + 0.1) and the mode logit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from smartpretrain.train.backbones.layers.graph import radius
from smartpretrain.train.backbones.parity import DEFAULT_PARITY
from smartpretrain.train.backbones.qcnet.features import QCNetBatch
from smartpretrain.train.backbones.qcnet.layers import AttentionLayer, FourierEmbedding, mlp_layer
from smartpretrain.train.backbones.qcnet.relative import ANGLE_COLUMNS, relative_encoding
from torch import nn
from torch.nn import functional as F


@dataclass
class SceneGraph:
    """Per-agent context edges of the queries (agent level: destination = agent row) and their raw encodings."""

    t2m: torch.Tensor  # [2, E] (agent step n·H + t, agent)
    r_t2m: torch.Tensor  # [E, 4]
    pl2m: torch.Tensor  # [2, E] (polygon, agent)
    r_pl2m: torch.Tensor  # [E, 3]
    a2m: torch.Tensor  # [2, E] (agent, agent)
    r_a2m: torch.Tensor  # [E, 3]
    query_agents: torch.Tensor  # bool [N]: agents whose queries read the scene


def scene_graph(batch: QCNetBatch, num_t2m_steps: int, pl2m_radius: float, a2m_radius: float,
                guarded: bool = True) -> SceneGraph:
    """The queries' context edges; `guarded` as relative.angle_between's (False under parity=official)."""
    n, h = batch.step_valid.shape
    active = batch.current_valid
    steps = torch.arange(h, device=active.device)
    src_mask = batch.step_valid & (steps >= h - num_t2m_steps) & active[:, None]
    agent, step = src_mask.nonzero(as_tuple=True)
    t2m = torch.stack([agent * h + step, agent])
    r_t2m = relative_encoding(batch.positions.reshape(-1, 2), batch.headings.reshape(-1), batch.origin,
                              batch.heading, t2m, time_delta=step - (h - 1), guarded=guarded)
    pl2m = radius(batch.pl_position, batch.origin, pl2m_radius, batch.pl_batch, batch.agent_batch,
                  dst_mask=active, num_groups=batch.num_scenes)
    r_pl2m = relative_encoding(batch.pl_position, batch.pl_orientation, batch.origin, batch.heading, pl2m,
                               guarded=guarded)
    a2m = radius(batch.origin, batch.origin, a2m_radius, batch.agent_batch, batch.agent_batch,
                 src_mask=batch.step_valid[:, -1], dst_mask=active, num_groups=batch.num_scenes)
    a2m = a2m[:, a2m[0] != a2m[1]]
    r_a2m = relative_encoding(batch.origin, batch.heading, batch.origin, batch.heading, a2m, guarded=guarded)
    return SceneGraph(t2m, r_t2m, pl2m, r_pl2m, a2m, r_a2m, active)


def _per_query(edges: torch.Tensor, r: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Agent-level edges (src, agent n) → query edges (src, n·K + q) for q < K, with r repeated."""
    q = torch.arange(k, device=edges.device)
    src = edges[0].repeat_interleave(k)
    dst = (edges[1][:, None] * k + q).reshape(-1)
    return torch.stack([src, dst]), r.repeat_interleave(k, dim=0)


def _query_pairs(active: torch.Tensor, k: int) -> torch.Tensor:
    """Edges between every two queries (self included) of each active agent."""
    agents = active.nonzero(as_tuple=True)[0]
    q = torch.arange(k, device=active.device)
    src = (agents[:, None, None] * k + q[None, :, None]).expand(-1, k, k)
    dst = (agents[:, None, None] * k + q[None, None, :]).expand(-1, k, k)
    return torch.stack([src.reshape(-1), dst.reshape(-1)])


class QueryStage(nn.Module):
    """`num_layers` × (t2m, pl2m, a2m attention), then attention among one agent's queries."""

    def __init__(self, dim: int, num_heads: int, head_dim: int, dropout: float, num_layers: int) -> None:
        super().__init__()

        def stack(has_pos_emb: bool = True) -> nn.ModuleList:
            return nn.ModuleList(AttentionLayer(dim, num_heads, head_dim, dropout, bipartite=True,
                                                has_pos_emb=has_pos_emb) for _ in range(num_layers))

        self.t2m_layers, self.pl2m_layers, self.a2m_layers = stack(), stack(), stack()
        self.m2m_layer = AttentionLayer(dim, num_heads, head_dim, dropout, bipartite=False, has_pos_emb=False)

    def forward(self, m: torch.Tensor, context: QueryContext) -> torch.Tensor:
        for t2m, pl2m, a2m in zip(self.t2m_layers, self.pl2m_layers, self.a2m_layers):
            m = t2m((context.x_t, m), context.r_t2m, context.t2m)
            m = pl2m((context.x_pl, m), context.r_pl2m, context.pl2m)
            m = a2m((context.x_a, m), context.r_a2m, context.a2m)
        return self.m2m_layer(m, None, context.m2m)


@dataclass
class QueryContext:
    """What the queries of one forward read: sources, query-level edges and embedded relative encodings."""

    x_t: torch.Tensor  # [N·H, D] encoded agent steps
    x_pl: torch.Tensor  # [L, D]
    x_a: torch.Tensor  # [N, D] agents at the current step
    t2m: torch.Tensor
    r_t2m: torch.Tensor
    pl2m: torch.Tensor
    r_pl2m: torch.Tensor
    a2m: torch.Tensor
    r_a2m: torch.Tensor
    m2m: torch.Tensor


class RelativeEmbeddings(nn.Module):
    """The Fourier embeddings of a decoder's three relative encodings (t2m, pl2m, a2m)."""

    def __init__(self, dim: int, num_bands: int, periodic_angles: bool, snap_angles: bool = True) -> None:
        super().__init__()
        self.r_t2m_emb = FourierEmbedding(4, dim, num_bands, ANGLE_COLUMNS, periodic_angles, snap_angles)
        self.r_pl2m_emb = FourierEmbedding(3, dim, num_bands, ANGLE_COLUMNS, periodic_angles, snap_angles)
        self.r_a2m_emb = FourierEmbedding(3, dim, num_bands, ANGLE_COLUMNS, periodic_angles, snap_angles)

    def context(self, graph: SceneGraph, x_a: torch.Tensor, x_pl: torch.Tensor, k: int) -> QueryContext:
        t2m, r_t2m = _per_query(graph.t2m, self.r_t2m_emb(graph.r_t2m), k)
        pl2m, r_pl2m = _per_query(graph.pl2m, self.r_pl2m_emb(graph.r_pl2m), k)
        a2m, r_a2m = _per_query(graph.a2m, self.r_a2m_emb(graph.r_a2m), k)
        return QueryContext(x_t=x_a.reshape(-1, x_a.shape[-1]), x_pl=x_pl, x_a=x_a[:, -1], t2m=t2m, r_t2m=r_t2m,
                            pl2m=pl2m, r_pl2m=r_pl2m, a2m=a2m, r_a2m=r_a2m,
                            m2m=_query_pairs(graph.query_agents, k))


@dataclass
class DecoderOutput:
    loc_propose: torch.Tensor  # [N, K, F, 2]
    scale_propose: torch.Tensor  # [N, K, F, 2]
    loc_refine: torch.Tensor  # [N, K, F, 2]
    scale_refine: torch.Tensor  # [N, K, F, 2]
    logits: torch.Tensor  # [N, K]


class QCNetDecoder(nn.Module):
    """K mode queries → proposed and refined Laplace trajectories in each agent's frame + mode logits."""

    def __init__(self, dim: int, num_heads: int, head_dim: int, num_bands: int, num_layers: int, dropout: float,
                 future_steps: int, num_modes: int, num_recurrent_steps: int, periodic_angles: bool = True,
                 parity: str = DEFAULT_PARITY) -> None:
        super().__init__()
        self.dim, self.future_steps, self.num_modes = dim, future_steps, num_modes
        self.num_recurrent_steps = num_recurrent_steps
        self.chunk = math.ceil(future_steps / num_recurrent_steps)
        self.mode_emb = nn.Embedding(num_modes, dim)
        self.relative = RelativeEmbeddings(dim, num_bands, periodic_angles, parity != "official")
        self.y_emb = FourierEmbedding(2, dim, num_bands)
        self.traj_emb = nn.GRU(dim, dim, num_layers=1, bias=True)
        self.traj_emb_h0 = nn.Parameter(torch.zeros(1, dim))
        self.propose = QueryStage(dim, num_heads, head_dim, dropout, num_layers)
        self.refine = QueryStage(dim, num_heads, head_dim, dropout, num_layers)
        self.to_loc_propose_pos = mlp_layer(dim, dim, self.chunk * 2)
        self.to_scale_propose_pos = mlp_layer(dim, dim, self.chunk * 2)
        self.to_loc_refine_pos = mlp_layer(dim, dim, future_steps * 2)
        self.to_scale_refine_pos = mlp_layer(dim, dim, future_steps * 2)
        self.to_pi = mlp_layer(dim, dim, 1)

    def forward(self, graph: SceneGraph, x_a: torch.Tensor, x_pl: torch.Tensor) -> DecoderOutput:
        n, k, f = x_a.shape[0], self.num_modes, self.future_steps
        context = self.relative.context(graph, x_a, x_pl, k)
        m = self.mode_emb.weight.repeat(n, 1)  # row n·K + q: query q of agent n
        locs, scales = [], []
        for _ in range(self.num_recurrent_steps):
            m = self.propose(m, context)
            locs.append(self.to_loc_propose_pos(m))
            scales.append(self.to_scale_propose_pos(m))
        steps = self.chunk * self.num_recurrent_steps
        loc_propose = torch.cat(locs, dim=-1).view(n, k, steps, 2)[:, :, :f].cumsum(dim=-2)
        scale_propose = (F.elu(torch.cat(scales, dim=-1).view(n, k, steps, 2)[:, :, :f]) + 1.0).cumsum(dim=-2) + 0.1
        y = self.y_emb(loc_propose.detach().reshape(-1, 2)).view(n * k, f, self.dim).transpose(0, 1)
        m = self.traj_emb(y, self.traj_emb_h0.unsqueeze(1).expand(1, n * k, self.dim).contiguous())[1].squeeze(0)
        m = self.refine(m, context)
        loc_refine = self.to_loc_refine_pos(m).view(n, k, f, 2) + loc_propose.detach()
        scale_refine = F.elu(self.to_scale_refine_pos(m).view(n, k, f, 2)) + 1.0 + 0.1
        return DecoderOutput(loc_propose, scale_propose, loc_refine, scale_refine, self.to_pi(m).view(n, k))


class SSLDecoder(nn.Module):
    """The released SmartPretrain's SSL decoder: one query per agent through the proposal stage, its state after
    each of the R recurrent steps, concatenated → [N, R·D]. No output heads, no refinement."""

    def __init__(self, dim: int, num_heads: int, head_dim: int, num_bands: int, num_layers: int, dropout: float,
                 num_recurrent_steps: int, periodic_angles: bool = True, parity: str = DEFAULT_PARITY) -> None:
        super().__init__()
        self.num_recurrent_steps = num_recurrent_steps
        self.mode_emb = nn.Embedding(1, dim)
        self.relative = RelativeEmbeddings(dim, num_bands, periodic_angles, parity != "official")
        self.propose = QueryStage(dim, num_heads, head_dim, dropout, num_layers)

    def forward(self, graph: SceneGraph, x_a: torch.Tensor, x_pl: torch.Tensor) -> torch.Tensor:
        context = self.relative.context(graph, x_a, x_pl, 1)
        m = self.mode_emb.weight.repeat(x_a.shape[0], 1)
        states = []
        for _ in range(self.num_recurrent_steps):
            m = self.propose(m, context)
            states.append(m)
        return torch.cat(states, dim=-1)
