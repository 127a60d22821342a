"""The contract between a backbone and everything model-agnostic (SSL wrapper, trainer, fine-tuning, metrics).

SmartPretrain is model-agnostic because it needs only one thing from a backbone: an embedding per agent of a
window. Everything else a backbone does (its features, its graph, its decoder and loss) stays behind this class.
`Backbone` is an `nn.Module` with abstract methods, so the SSL wrapper can copy it for its momentum branch, the
trainer can move and checkpoint it, and a missing method is an error when the class is instantiated, not deep
inside a run. Registered families (family.py, registry.py) bring their presets and their training recipes (recipe.py).

Conventions every implementation keeps (tests/train/backbones/test_backbone_contract.py checks each on every
registered family's smallest preset, which is therefore its CPU preset):
- `featurize(scenario)` reads steps `current_step - history_steps + 1 .. current_step` as history
  (agent_history.py cuts them, and keeps the agents observed at least once in them, in source row order: the
  window's leak rule) and the steps after it up to `future_steps` as the label (future_targets.py). A
  pre-training window (train/data/views.py) has `current_step = H - 1` and no future; a downstream sample is a
  whole converted scenario. So a featurized window and a featurized downstream sample have the same layout. A
  backbone may normalise the whole scene to one agent's frame (Forecast-MAE: the focal agent), so two windows may
  hold different agent sets and frames: nothing generic pairs agents by row, only by (scene, track id) through
  `agent_index`. Samples and batches derive from scene_batch.py's `SceneSample` / `SceneBatch`.
- The past never sees the future: every field of a featurized sample except `label_fields` is computed from
  steps <= current_step only (agent set, frames, features), so deleting the steps after it changes nothing but
  the labels.
- `encode(batch)` and `ssl_embedding(batch)` are pure: they never mutate `batch` (HiVT's official forward rotates
  its targets in place, which breaks any second call on the same batch — e.g. the two views of SSL).
- Agents of a batch are flat: `agent_index(batch)` names each embedding row by (scene in batch, track id) and
  gives its pose (origin, heading): the frame the backbone's `Prediction` is in, and so the frame of the
  reconstruction target (train/data/pair_batch.py). Which rows a benchmark scores follows from the names
  (train/tasks/scoring.py), not from the backbone. Rotating and shifting a scene moves these frames with it and
  changes neither the embeddings nor the agent-frame predictions (parity=project).
- `forward(batch)` is the whole supervised path, so nothing generic decodes from embeddings alone. A model whose
  SSL representation is not its encoder output returns it from `ssl_embedding` as one row per agent
  (`ssl_embed_dim` wide; QCNet's SSL decoder queries), and `ssl_state_dict` names the weights behind it (what SSL
  trains and the momentum branch averages; the SSL wrapper sets exactly those trainable, so a model may create
  SSL-only weights frozen for fine-tuning) while `encoder_state_dict` stays what fine-tuning receives.
- A masked-token objective (`--objective mae`, train/mae/) needs the model's tokens before its transformer blocks:
  a backbone offers them by also deriving from `MaskedTokenBackbone` below (Forecast-MAE); the objective refuses
  any other with a message naming the backbone.
- A family may register pre-training options (family.py `pretrain_options`: HPNet's `num_modes=1`), applied by
  pre-training unless the run gives its own and not written to the encoder file, so fine-tuning builds the
  preset's values; its `load_encoder_state_dict` then adapts the weights (HPNet tiles its mode token).
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from smartpretrain.schema import Scenario
from torch import nn


@dataclass
class Prediction:
    """K trajectories per agent in each agent's own frame at its current step (x along its heading) + mode logits.

    `trajectories` [N, K, F, 2] metres; `logits` [N, K] (softmax gives the mode probabilities); `scale`
    [N, K, F, 2] optional spread (HiVT's Laplace scale), None for deterministic decoders.
    """

    trajectories: torch.Tensor
    logits: torch.Tensor
    scale: torch.Tensor | None = None

    @property
    def probabilities(self) -> torch.Tensor:
        return self.logits.softmax(dim=-1)

    def full_precision(self) -> Prediction:
        """The same prediction with half-precision (bf16/fp16) tensors in float32: what losses read under
        autocast (runtime/precision.py). float32 and float64 stay as they are."""
        from smartpretrain.train.runtime.precision import full_precision

        # Every field, of this class or of a backbone's subclass (QCNet's proposal, HPNet's per-step predictions):
        # the backbone's own loss reads them.
        return dataclasses.replace(self, **{f.name: full_precision(getattr(self, f.name))
                                            for f in dataclasses.fields(self)})


@dataclass
class AgentIndex:
    """Names the rows of `encode`'s output: row i is agent `track_id[i]` of scene `scene[i]` of the batch."""

    scene: torch.Tensor  # int64 [N]
    track_id: list[str]
    # Pose of each agent at its current step in the scene frame: the frame of its predictions (and of its
    # reconstruction target), to map agent-frame outputs back (metrics, PNGs).
    origin: torch.Tensor  # float32 [N, 2]
    heading: torch.Tensor  # float32 [N]


class Backbone(nn.Module, ABC):
    """What every backbone implements (module doc for the conventions)."""

    label_fields: ClassVar[tuple[str, ...]]  # the sample fields that hold the future (all others must be causal)

    def __init__(self, *, history_steps: int, future_steps: int, num_modes: int, embed_dim: int) -> None:
        super().__init__()
        self.history_steps = history_steps  # H: observed steps a sample holds, current step included
        self.future_steps = future_steps  # F: predicted steps
        self.num_modes = num_modes  # K
        self.embed_dim = embed_dim  # D of `encode`'s output

    # --- data (also run inside DataLoader workers: CPU tensors, no globals) ---------------------------------------

    @abstractmethod
    def featurize(self, scenario: Scenario) -> Any:
        """One scenario (a window or a downstream sample) → the backbone's own sample (CPU tensors)."""

    @abstractmethod
    def collate(self, samples: Sequence[Any]) -> Any:
        """Samples → one batch; must also work inside DataLoader workers (no CUDA, no globals)."""

    @abstractmethod
    def to_device(self, batch: Any, device: torch.device) -> Any:
        """The batch on `device` (a new object; the input stays as it was)."""

    @abstractmethod
    def agent_index(self, batch: Any) -> AgentIndex:
        """Who each row of `encode`'s (and `ssl_embedding`'s) output is, and the frame of its prediction."""

    # --- model --------------------------------------------------------------------------------------------------

    @abstractmethod
    def encode(self, batch: Any) -> torch.Tensor:
        """Per-agent embeddings [N, D] of what fine-tuning transfers (HiVT: the global interactor's output).
        Pure: `batch` is not mutated."""

    @abstractmethod
    def forward(self, batch: Any) -> Prediction:
        """The whole supervised path: multi-modal future per agent (what DDP wraps, what evaluation calls)."""

    @abstractmethod
    def loss(self, batch: Any, prediction: Prediction) -> torch.Tensor:
        """The model's own supervised objective on the batch's labels (scalar)."""

    @abstractmethod
    def has_labels(self, batch: Any) -> torch.Tensor:
        """Bool [N]: agents the supervised loss trains on (the model's own recipe decides which)."""

    @abstractmethod
    def targets(self, batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """The future [N, F, 2] in each agent's frame (as `Prediction.trajectories`) and its validity [N, F]."""

    @abstractmethod
    def encoder_state_dict(self) -> dict[str, torch.Tensor]:
        """The weights pre-training transfers (everything `encode` uses)."""

    # --- SmartPretrain's hooks (defaults: the encoder itself) ----------------------------------------------------

    @property
    def ssl_embed_dim(self) -> int:
        """Width of `ssl_embedding`'s rows."""
        return self.embed_dim

    def ssl_embedding(self, batch: Any) -> torch.Tensor:
        """Per-agent embeddings [N, ssl_embed_dim] that TCL contrasts and TRL decodes, rows as `agent_index`
        names them. Pure. Default: `encode(batch)`; a model whose SSL representation is not its encoder output
        (QCNet's SSL decoder queries) returns that instead."""
        return self.encode(batch)

    def ssl_state_dict(self) -> dict[str, torch.Tensor]:
        """The weights behind `ssl_embedding`: what SSL trains and the momentum branch averages (found by tensor
        storage, so these must be the module's own tensors, not copies). Default: `encoder_state_dict()`."""
        return self.encoder_state_dict()

    def load_encoder_state_dict(self, weights: dict[str, torch.Tensor]) -> tuple[list[str], list[str]]:
        """Load exported encoder weights for fine-tuning; returns (missing, unexpected) keys. A tensor whose shape
        differs is a ValueError naming it (a model that reshapes on purpose, e.g. HPNet tiling K = 1 mode tokens
        to 6, overrides this)."""
        own = self.state_dict()
        mismatched = [f"{k}: file {tuple(v.shape)} vs model {tuple(own[k].shape)}" for k, v in weights.items()
                      if k in own and own[k].shape != v.shape]
        if mismatched:
            raise ValueError("; ".join(mismatched[:5]) + (" ..." if len(mismatched) > 5 else ""))
        result = self.load_state_dict(weights, strict=False)
        return sorted(result.missing_keys), sorted(result.unexpected_keys)


@dataclass
class Tokens:
    """A batch's embedded tokens by group (Forecast-MAE: "history", "future", "lane"), before or after the
    encoder's shared blocks: `values[g]` [n_g, D], `scene[g]` [n_g] int64 (scene in batch), `valid[g]` [n_g] bool
    (False: the token takes no part, e.g. an agent without a future), `pose[g]` [n_g, 4] where the token sits in
    the model's frame (x, y, cos, sin of its heading; what a decoder's position embedding reads). The rows of the
    agent groups ("history", "future") are the rows `agent_index` names."""

    values: dict[str, torch.Tensor]
    scene: dict[str, torch.Tensor]
    valid: dict[str, torch.Tensor]
    pose: dict[str, torch.Tensor]
    num_scenes: int

    def only(self, visible: dict[str, torch.Tensor]) -> Tokens:
        """The same tokens with `valid` narrowed to `visible[g]` (groups not named are dropped entirely)."""
        groups = list(self.values)
        return Tokens(values=dict(self.values), scene=dict(self.scene), pose=dict(self.pose),
                      valid={g: self.valid[g] & visible[g] if g in visible else torch.zeros_like(self.valid[g])
                             for g in groups}, num_scenes=self.num_scenes)


@dataclass(frozen=True)
class TokenSpec:
    """What a masked-token objective builds its decoder for: the token width, a head count that divides it, and
    per group the number of xy points each token's reconstruction target holds."""

    dim: int
    num_heads: int
    target_points: dict[str, int]


class MaskedTokenBackbone(ABC):
    """What an objective that masks a model's tokens needs (Forecast-MAE's MAE objective), next to `Backbone`:
    the tokens, the encoder's shared blocks over any subset of them, and what each token encodes. A backbone
    offers it by deriving from both classes; the MAE objective refuses any other backbone with a clear message.

    Agent tokens come in two groups over the same rows: "history" (the model's own input) and "future" (embedded
    from the label fields, only in pre-training). The future embedding is not part of the forecasting model, so it
    is added by `enable_future_tokens` (the objective calls it when it is built) and is never in
    `encoder_state_dict`."""

    @abstractmethod
    def token_spec(self) -> TokenSpec:
        """Token width, heads and per-group target sizes."""

    @abstractmethod
    def enable_future_tokens(self) -> None:
        """Add the modules that embed "future" tokens (pre-training only; idempotent)."""

    @abstractmethod
    def tokens(self, batch: Any) -> Tokens:
        """Every token of the batch, embedded but not yet mixed by the encoder's blocks ("future" too once
        enabled: MAE pre-trains on whole scenarios). Pure."""

    @abstractmethod
    def encode_tokens(self, tokens: Tokens) -> Tokens:
        """The encoder's shared blocks over the valid tokens (an objective passes the visible ones: `valid` False
        drops a token) → the encoded tokens, same groups and rows (zero where not valid)."""

    @abstractmethod
    def token_targets(self, batch: Any) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """Per group, what its tokens encode: (target [n_g, points, 2], valid [n_g, points]) — an agent's history
        relative to its position at the current step, its future in the Prediction frame, a lane's points
        relative to its centre — for a decoder to reconstruct masked tokens from the encoded ones."""

    @abstractmethod
    def token_state_dict(self) -> dict[str, torch.Tensor]:
        """The weights `tokens` and `encode_tokens` use (the encoder and the future embedding): what a masked-token
        objective trains (by tensor storage, as `ssl_state_dict`)."""
