"""The contract between a backbone and everything model-agnostic (SSL wrapper, trainer, fine-tuning, metrics).

SmartPretrain is model-agnostic because it needs only one thing from a backbone: an embedding per agent of a
window. Everything else a backbone does (its features, its graph, its decoder and loss) stays behind this protocol.

Conventions every implementation keeps:
- `featurize(scenario)` reads steps `current_step - history_steps + 1 .. current_step` as history. A pre-training
  window (train/views.py) has `current_step = H - 1` and no future; a downstream sample is a whole converted
  scenario, whose steps after `current_step` up to `future_steps` become the supervised label when present.
  Only agents observed at least once in the history are kept (the window's leak rule), in source row order, so a
  featurized window and a featurized downstream sample have the same layout.
- `encode(batch)` is pure: it never mutates `batch` (HiVT's official forward rotates its targets in place, which
  breaks any second call on the same batch — e.g. the two views of SSL).
- Agents of a batch are flat: `agent_index(batch)` names each embedding row by (scene in batch, track id).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from ...schema import Scenario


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


@dataclass
class AgentIndex:
    """Names the rows of `encode`'s output: row i is agent `track_id[i]` of scene `scene[i]` of the batch."""

    scene: torch.Tensor  # int64 [N]
    track_id: list[str]
    # Pose of each agent at its current step in the scene frame: to map agent-frame outputs back (metrics, PNGs).
    origin: torch.Tensor  # float32 [N, 2]
    heading: torch.Tensor  # float32 [N]


@runtime_checkable
class Backbone(Protocol):
    """What every backbone implements (HiVT first; QCNet, Forecast-MAE, HPNet follow the same contract)."""

    history_steps: int  # H: observed steps a sample holds, current step included
    future_steps: int  # F: predicted steps
    num_modes: int  # K
    embed_dim: int  # D of `encode`'s output

    def featurize(self, scenario: Scenario) -> Any:
        """One scenario (a window or a downstream sample) → the backbone's own sample (CPU tensors)."""

    def collate(self, samples: Sequence[Any]) -> Any:
        """Samples → one batch; must also work inside DataLoader workers (no CUDA, no globals)."""

    def to_device(self, batch: Any, device: torch.device) -> Any:
        """The batch on `device` (a new object; the input stays as it was)."""

    def agent_index(self, batch: Any) -> AgentIndex:
        """Who each row of `encode`'s output is."""

    def encode(self, batch: Any) -> torch.Tensor:
        """Per-agent embeddings [N, D] (HiVT: the global interactor's output). Pure: `batch` is not mutated."""

    def decode(self, batch: Any, embeddings: torch.Tensor) -> Prediction:
        """Multi-modal future per agent from its embedding (and whatever of `batch` the decoder reads)."""

    def loss(self, batch: Any, prediction: Prediction) -> torch.Tensor:
        """The model's own supervised objective on the batch's labels (scalar)."""

    def forward(self, batch: Any) -> Prediction:
        """`decode(batch, encode(batch))` (so a DDP wrapper sees the whole supervised forward)."""

    def has_labels(self, batch: Any) -> torch.Tensor:
        """Bool [N]: agents the supervised loss trains on (the model's own recipe decides which)."""

    def scored(self, batch: Any) -> torch.Tensor:
        """Bool [N]: agents the benchmark scores (AV1 AGENT, AV2 focal/scored, WOMD tracks_to_predict)."""

    def targets(self, batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """The future [N, F, 2] in each agent's frame (as `Prediction.trajectories`) and its validity [N, F]."""

    def encoder_state_dict(self) -> dict[str, torch.Tensor]:
        """The weights pre-training transfers (everything `encode` uses)."""
