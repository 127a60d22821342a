"""The label half of a featurized sample: the steps after the current one, for the agents an `AgentHistory` kept.

The only place a backbone's featurize reads a scenario beyond its current step. What comes out of it may go into
a family's `label_fields` only (tests/train/backbones/test_backbone_contract.py deletes the future and compares).
A pre-training window (current step = its last step) has no future: every step is unobserved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.agent_history import AgentHistory
from smartpretrain.train.frames import to_agent_frame


@dataclass(frozen=True, eq=False)
class FutureTargets:
    """Steps current_step+1 .. current_step+F that the scenario holds, for n agents."""

    positions: np.ndarray  # float64 [n, F, 2] scene frame, zero where unobserved
    valid: np.ndarray  # bool [n, F] observed

    @classmethod
    def of(cls, scenario: Scenario, history: AgentHistory, future_steps: int) -> FutureTargets:
        n, horizon = history.num_agents, scenario.valid.shape[1]
        steps = np.arange(scenario.current_step + 1, scenario.current_step + 1 + future_steps)
        inside = steps < horizon
        valid = np.zeros((n, future_steps), dtype=bool)
        positions = np.zeros((n, future_steps, 2), dtype=np.float64)
        if inside.any():
            valid[:, inside] = scenario.valid[history.rows][:, steps[inside]]
            positions[:, inside] = scenario.position[history.rows][:, steps[inside], :2]
        positions[~valid] = 0.0
        return cls(positions=positions, valid=valid)

    def in_agent_frames(self, origin: np.ndarray, heading: np.ndarray, valid: np.ndarray,
                        scene_dtype: type = np.float64) -> np.ndarray:
        """float32 [n, F, 2]: the future in each agent's frame (`origin` [n, 2], `heading` [n]), zero where `valid`
        [n, F] is False (a family's label validity: the future's, narrowed by its own rules). `scene_dtype`: the
        scene-frame positions are rounded to it first (HiVT's labels come from float32 scene positions)."""
        if not self.positions.shape[0]:
            return np.zeros(self.positions.shape, dtype=np.float32)
        out = to_agent_frame(self.positions.astype(scene_dtype, copy=False), origin, heading)
        out[~valid] = 0.0
        return out
