"""Two test backbones for the probes, built so the probes can fail: one whose embedding is noise (independent of
its input: retrieval at chance, a linear probe no better than predicting the mean), one that cheats (its
embedding names the agent and holds its true future, which no real encoder may see: near-perfect probes)."""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np
import torch
from smartpretrain.schema import Scenario
from tiny_backbone import TinyBackbone

CODE_DIM = 16


def _identity_code(scenario_id: str, track_id: str) -> np.ndarray:
    """A random unit vector fixed by (scenario, track): the same in every window of one agent."""
    rng = np.random.default_rng(zlib.crc32(f"{scenario_id}/{track_id}".encode()))
    code = rng.standard_normal(CODE_DIM)
    return code / np.linalg.norm(code)


class CheatingBackbone(TinyBackbone):
    """Embedding = [who the agent is (a code of scenario and track id), its true displacement at +1, +2, +3 s in its
    frame at the current step (zero in windows, which have no future)]."""

    def __init__(self, history_steps: int = 10, future_steps: int = 30, dt: float = 0.1) -> None:
        self.horizon_steps = [round(h / dt) for h in (1.0, 2.0, 3.0)]
        super().__init__(history_steps=history_steps, future_steps=future_steps,
                         embed_dim=CODE_DIM + 2 * len(self.horizon_steps))

    def featurize(self, scenario: Scenario) -> dict[str, Any]:
        sample = super().featurize(scenario)
        codes = np.stack([_identity_code(scenario.scenario_id, t) for t in sample["track_id"]]) \
            if sample["track_id"] else np.zeros((0, CODE_DIM))
        future = sample["label"][:, [k - 1 for k in self.horizon_steps]].reshape(len(codes), -1)
        sample["cheat"] = torch.cat([torch.tensor(codes, dtype=torch.float32) * 10.0, future], dim=1)
        return sample

    def collate(self, samples: Any) -> dict[str, Any]:
        batch = super().collate(samples)
        batch["cheat"] = torch.cat([s["cheat"] for s in samples])
        return batch

    def encode(self, batch: dict[str, Any]) -> torch.Tensor:
        return batch["cheat"]


class NoiseBackbone(TinyBackbone):
    """Embedding = Gaussian noise, redrawn on every call: carries nothing about the agent."""

    def __init__(self, history_steps: int = 10, embed_dim: int = 16, seed: int = 0) -> None:
        super().__init__(history_steps=history_steps, future_steps=30, embed_dim=embed_dim)
        self.generator = torch.Generator().manual_seed(seed)

    def encode(self, batch: dict[str, Any]) -> torch.Tensor:
        return torch.randn(len(batch["track_id"]), self.embed_dim, generator=self.generator)
