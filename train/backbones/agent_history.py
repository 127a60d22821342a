"""The causal half of a featurized sample: the agents of a scenario over the H steps that end at its current step.

Every backbone reads the same history (base.py's conventions): steps current_step-H+1 .. current_step, steps
before 0 unobserved, the agents observed at least once in it kept in source row order. `AgentHistory.of` cuts the
scenario's per-step arrays at the current step before it reads anything, so nothing built from an `AgentHistory`
can see the future; the labels come from `FutureTargets` (future_targets.py), the only reader of later steps.
A family narrows or reorders the agents with `take` (Forecast-MAE's radius, HPNet's official order).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from smartpretrain.schema import Scenario


@dataclass(frozen=True, eq=False)
class AgentHistory:
    """n kept agents × H history steps. Per-step arrays are zero where the step lies before the scenario; the
    schema's validity flags come as they are (a family combines them with `valid` as its rules say)."""

    steps: np.ndarray  # int64 [H] scenario step of each history position (negative: before the scenario)
    inside: np.ndarray  # bool [H] the step exists in the scenario
    rows: np.ndarray  # int64 [n] scenario row of each kept agent
    track_id: list[str]  # [n]
    agent_type: np.ndarray  # [n] schema AgentType
    valid: np.ndarray  # bool [n, H] observed
    positions: np.ndarray  # float64 [n, H, 2] scene frame, zero where unobserved
    headings: np.ndarray  # float64 [n, H] the schema's heading
    heading_valid: np.ndarray  # bool [n, H] the schema's heading_valid
    velocities: np.ndarray  # [n, H, 2] the schema's velocity (its dtype)
    velocity_valid: np.ndarray  # bool [n, H] the schema's velocity_valid

    @classmethod
    def of(cls, scenario: Scenario, history_steps: int) -> AgentHistory:
        """The agents observed at least once in the `history_steps` steps ending at the current step."""
        current = scenario.current_step
        past = slice(0, current + 1)  # everything below reads these steps only
        valid_past = scenario.valid[:, past]
        steps = np.arange(current - history_steps + 1, current + 1)
        inside = (steps >= 0) & (steps < valid_past.shape[1])
        seen = steps[inside]
        observed = np.zeros((scenario.num_agents, history_steps), dtype=bool)
        observed[:, inside] = valid_past[:, seen]
        rows = np.flatnonzero(observed.any(axis=1))
        n = rows.size

        def gather(array: np.ndarray, dtype: type | np.dtype) -> np.ndarray:
            out = np.zeros((n, history_steps, *array.shape[2:]), dtype=dtype)
            out[:, inside] = array[rows, past][:, seen]
            return out

        valid = observed[rows]
        positions = gather(scenario.position[..., :2], np.float64)
        positions[~valid] = 0.0
        return cls(steps=steps, inside=inside, rows=rows, track_id=[scenario.track_id[i] for i in rows],
                   agent_type=scenario.agent_type[rows], valid=valid, positions=positions,
                   headings=gather(scenario.heading, np.float64), heading_valid=gather(scenario.heading_valid, bool),
                   velocities=gather(scenario.velocity, scenario.velocity.dtype),
                   velocity_valid=gather(scenario.velocity_valid, bool))

    def take(self, index: np.ndarray) -> AgentHistory:
        """The agents `index` (positions into this history's agents, in that order)."""
        per_agent = {f.name: getattr(self, f.name)[index] for f in fields(self)
                     if f.name not in ("steps", "inside", "track_id")}
        return AgentHistory(steps=self.steps, inside=self.inside, track_id=[self.track_id[i] for i in index],
                            **per_agent)

    @property
    def num_agents(self) -> int:
        return int(self.rows.size)

    @property
    def history_steps(self) -> int:
        return int(self.steps.size)

    @property
    def last(self) -> np.ndarray:
        """int64 [n]: each agent's last observed history step (H - 1 when it is observed at the current step)."""
        return self.history_steps - 1 - np.argmax(self.valid[:, ::-1], axis=1)

    @property
    def current_valid(self) -> np.ndarray:
        """bool [n]: observed at the current step."""
        return self.valid[:, -1].copy()

    def at_last(self, array: np.ndarray) -> np.ndarray:
        """`array` [n, H, ...] at each agent's last observed history step → [n, ...]."""
        return array[np.arange(self.num_agents), self.last]

    @property
    def origin(self) -> np.ndarray:
        """float64 [n, 2]: each agent's position at its last observed history step."""
        return self.at_last(self.positions)

    def both_observed(self) -> np.ndarray:
        """bool [n, H]: the step and the one before it are observed (never the first history step): where a step
        has a motion vector."""
        both = np.zeros_like(self.valid)
        both[:, 1:] = self.valid[:, 1:] & self.valid[:, :-1]
        return both

    def motion(self) -> np.ndarray:
        """float64 [n, H, 2]: p[t] - p[t-1] where both steps are observed, else zero."""
        out = np.zeros_like(self.positions)
        out[:, 1:] = np.where(self.both_observed()[:, 1:, None], self.positions[:, 1:] - self.positions[:, :-1], 0.0)
        return out
