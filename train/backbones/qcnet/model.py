"""QCNet (Zhou et al., CVPR 2023) as a Backbone (../base.py): scene-centric, every agent of a scene in one pass.

Pieces: features.py + polygons.py + crosswalk.py + vocabulary.py (Scenario → sample → batch), layers.py and
relative.py (attention with relative positional encodings, Fourier embeddings), encoder.py (map and agent encoders),
decoder.py (the mode-query decoder and the SSL decoder), loss.py (the official objective), official.py (official
checkpoints' names). __init__.py registers the presets and recipes.

What each contract method is here:
- `encode` = the agent encoder's state at the current step [N, D]: what fine-tuning transfers
  (`encoder_state_dict`: map encoder + agent encoder).
- `ssl_embedding`, chosen by `ssl_embedding`: "agent" (default: bench/pretrain_effect.py favours it: docs/figures.md)
  = `encode`; "decoder" (the released SmartPretrain's) = the SSL decoder's query after each of the R
  recurrent steps, concatenated [N, R·D]. With "decoder",
  `ssl_state_dict` is encoder + SSL decoder. The SSL decoder is trained by SmartPretrain only: its parameters are
  created frozen (requires_grad False) so that fine-tuning, which never runs it, neither updates it nor leaves DDP
  unused parameters; the SSL wrapper unfreezes exactly what `ssl_state_dict` names.
- `forward` = encoder + decoder: the refined trajectories, their Laplace scales and the mode logits in each agent's
  frame, with the proposal kept for the loss (`QCNetPrediction`).
- `has_labels` = QCNet's predict mask: every agent observed at the current step with a label.
Recurrent steps split the future into R chunks of ceil(F/R) steps (the last cut): F = 60 gives the official 3 × 20,
and F = 30 (AV1) or 80 (WOMD) work with the same R. `num_t2m_steps` is capped at the history length.

`parity` (../parity.py): "project" (default) = this project's deviations (docs/reproduce.md lists them): angles
through the circle's own Fourier basis (`periodic_angles`), a 1 mm guard on vector angles. "official" turns them
all off: raw-angle Fourier features with the official learnt frequencies and no ±π snap, the official
atan2(c × v, c · v) angle, and the official vocabularies (vocabulary.py), so that `qcnet` has the official
7,660,673 parameters and official checkpoints load by name (official.py). `periodic_angles` None follows the
parity; False under "project" is the raw embedding with angles within 1e-4 of ±π read as -π (layers.py), True
under "official" is refused. Under both, queries read the scene for the agents observed at the current step: the
official query rule (the agent has a future label) would read the future.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.base import AgentIndex, Backbone, Prediction
from smartpretrain.train.backbones.layers.init import init_weights
from smartpretrain.train.backbones.parity import DEFAULT_PARITY, check_parity
from smartpretrain.train.backbones.qcnet.decoder import QCNetDecoder, SceneGraph, SSLDecoder, scene_graph
from smartpretrain.train.backbones.qcnet.encoder import AgentEncoder, MapEncoder
from smartpretrain.train.backbones.qcnet.features import LABEL_FIELDS, QCNetBatch, QCNetSample, collate, featurize
from smartpretrain.train.backbones.qcnet.loss import qcnet_loss
from torch import nn

ENCODER_PREFIXES = ("map_encoder.", "agent_encoder.")
SSL_DECODER_PREFIX = "ssl_decoder."
SSL_EMBEDDINGS = ("decoder", "agent")


@dataclass
class QCNetPrediction(Prediction):
    """The refined trajectories (`trajectories`, `scale`, `logits`) and the proposal they refine."""

    proposal: torch.Tensor | None = None  # [N, K, F, 2]
    proposal_scale: torch.Tensor | None = None  # [N, K, F, 2]


def _init(module: nn.Module) -> None:
    """QCNet's initialisation: Xavier linears, N(0, 0.02²) embeddings, GRU input weights Xavier and recurrent
    weights orthogonal per gate, zero biases, unit LayerNorms."""
    init_weights(module)
    if isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
    elif isinstance(module, nn.GRU):
        for name, param in module.named_parameters():
            if name.startswith("weight_ih"):
                for gate in param.data.chunk(3, 0):
                    nn.init.xavier_uniform_(gate)
            elif name.startswith("weight_hh"):
                for gate in param.data.chunk(3, 0):
                    nn.init.orthogonal_(gate)
            else:
                nn.init.zeros_(param)


class QCNet(Backbone):
    """QCNet as a Backbone (module doc)."""

    label_fields = LABEL_FIELDS

    def __init__(
        self,
        embed_dim: int = 128,
        history_steps: int = 50,
        future_steps: int = 60,
        num_modes: int = 6,
        num_heads: int = 8,
        head_dim: int = 16,
        num_freq_bands: int = 64,
        num_map_layers: int = 1,
        num_agent_layers: int = 2,
        num_dec_layers: int = 2,
        num_recurrent_steps: int = 3,
        dropout: float = 0.1,
        pl2pl_radius: float = 150.0,
        time_span: int = 10,
        pl2a_radius: float = 50.0,
        a2a_radius: float = 50.0,
        num_t2m_steps: int = 30,
        pl2m_radius: float = 150.0,
        a2m_radius: float = 150.0,
        max_boundary_offset_m: float = 5.0,
        ssl_embedding: str = "agent",
        periodic_angles: bool | None = None,
        parity: str = DEFAULT_PARITY,
    ) -> None:
        super().__init__(history_steps=history_steps, future_steps=future_steps, num_modes=num_modes,
                         embed_dim=embed_dim)
        if ssl_embedding not in SSL_EMBEDDINGS:
            raise ValueError(f"ssl_embedding must be one of {SSL_EMBEDDINGS}, got {ssl_embedding!r}")
        if num_recurrent_steps < 1 or num_recurrent_steps > future_steps:
            raise ValueError(f"num_recurrent_steps must be in [1, future_steps={future_steps}], "
                             f"got {num_recurrent_steps}")
        self.parity = check_parity(parity, "qcnet")
        official = parity == "official"
        if official and periodic_angles:
            raise ValueError("qcnet: periodic_angles=true is a project deviation; parity=official embeds raw angles")
        periodic_angles = not official if periodic_angles is None else periodic_angles
        self.ssl_embedding_kind = ssl_embedding
        self.num_recurrent_steps = num_recurrent_steps
        self.max_boundary_offset_m = max_boundary_offset_m
        self.num_t2m_steps = min(num_t2m_steps, history_steps)
        self.pl2m_radius, self.a2m_radius = pl2m_radius, a2m_radius
        common = dict(dim=embed_dim, num_heads=num_heads, head_dim=head_dim, num_bands=num_freq_bands,
                      dropout=dropout, periodic_angles=periodic_angles, parity=parity)
        self.map_encoder = MapEncoder(num_layers=num_map_layers, pl2pl_radius=pl2pl_radius, **common)
        self.agent_encoder = AgentEncoder(num_layers=num_agent_layers, time_span=time_span, pl2a_radius=pl2a_radius,
                                          a2a_radius=a2a_radius, **common)
        self.decoder = QCNetDecoder(num_layers=num_dec_layers, future_steps=future_steps, num_modes=num_modes,
                                    num_recurrent_steps=num_recurrent_steps, **common)
        self.ssl_decoder = (SSLDecoder(num_layers=num_dec_layers, num_recurrent_steps=num_recurrent_steps, **common)
                            if ssl_embedding == "decoder" else None)
        self.apply(_init)
        if self.ssl_decoder is not None:
            self.ssl_decoder.requires_grad_(False)

    # --- data ----------------------------------------------------------------------------------------------

    def featurize(self, scenario: Scenario) -> QCNetSample:
        return featurize(scenario, self.history_steps, self.future_steps, self.max_boundary_offset_m, self.parity)

    def collate(self, samples: Sequence[QCNetSample]) -> QCNetBatch:
        return collate(samples)

    def to_device(self, batch: QCNetBatch, device: torch.device) -> QCNetBatch:
        return batch.to(device)

    def agent_index(self, batch: QCNetBatch) -> AgentIndex:
        return AgentIndex(scene=batch.agent_batch, track_id=list(batch.track_id), origin=batch.origin,
                          heading=batch.heading)

    def has_labels(self, batch: QCNetBatch) -> torch.Tensor:
        return batch.y_valid.any(dim=-1)

    def targets(self, batch: QCNetBatch) -> tuple[torch.Tensor, torch.Tensor]:
        return batch.y, batch.y_valid

    # --- model ---------------------------------------------------------------------------------------------

    def _scene(self, batch: QCNetBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """(agent states [N, H, D], polygon states [L, D])."""
        x_pl = self.map_encoder(batch)
        return self.agent_encoder(batch, x_pl), x_pl

    def _graph(self, batch: QCNetBatch) -> SceneGraph:
        return scene_graph(batch, self.num_t2m_steps, self.pl2m_radius, self.a2m_radius,
                           guarded=self.parity != "official")

    def encode(self, batch: QCNetBatch) -> torch.Tensor:
        """Agent encoder states at the current step [N, D]."""
        return self._scene(batch)[0][:, -1]

    @property
    def ssl_embed_dim(self) -> int:
        return self.embed_dim * (self.num_recurrent_steps if self.ssl_decoder is not None else 1)

    def ssl_embedding(self, batch: QCNetBatch) -> torch.Tensor:
        x_a, x_pl = self._scene(batch)
        if self.ssl_decoder is None:
            return x_a[:, -1]
        return self.ssl_decoder(self._graph(batch), x_a, x_pl)

    def ssl_state_dict(self) -> dict[str, torch.Tensor]:
        keep = ENCODER_PREFIXES + ((SSL_DECODER_PREFIX,) if self.ssl_decoder is not None else ())
        return {k: v for k, v in self.state_dict(keep_vars=True).items() if k.startswith(keep)}

    def forward(self, batch: QCNetBatch) -> QCNetPrediction:
        x_a, x_pl = self._scene(batch)
        out = self.decoder(self._graph(batch), x_a, x_pl)
        return QCNetPrediction(trajectories=out.loc_refine, logits=out.logits, scale=out.scale_refine,
                               proposal=out.loc_propose, proposal_scale=out.scale_propose)

    def loss(self, batch: QCNetBatch, prediction: Prediction) -> torch.Tensor:
        """QCNet's objective (loss.py) over `has_labels` agents; 0 (still tied to the prediction) without any."""
        return self.loss_terms(batch, prediction)["loss"]

    def loss_terms(self, batch: QCNetBatch, prediction: Prediction) -> dict[str, torch.Tensor]:
        if not isinstance(prediction, QCNetPrediction) or prediction.proposal is None or prediction.scale is None \
                or prediction.proposal_scale is None:
            raise ValueError("QCNet's loss needs its own prediction (proposal and refinement with scales)")
        keep = self.has_labels(batch)
        if not bool(keep.any()):
            zero = (prediction.trajectories.sum() + prediction.logits.sum() + prediction.scale.sum()
                    + prediction.proposal.sum() + prediction.proposal_scale.sum()) * 0.0
            return {"loss": zero, "propose": zero.detach(), "refine": zero.detach(), "cls": zero.detach()}
        return qcnet_loss(prediction.proposal[keep], prediction.proposal_scale[keep], prediction.trajectories[keep],
                          prediction.scale[keep], prediction.logits[keep], batch.y[keep], batch.y_valid[keep])

    def encoder_state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items() if k.startswith(ENCODER_PREFIXES)}

    def supervised_parameter_count(self) -> int:
        """Parameters of the supervised model (encoder + decoder), the count the official code reports."""
        return sum(p.numel() for name, p in self.named_parameters() if not name.startswith(SSL_DECODER_PREFIX))
