"""What a tracker on the ego would record of the simulated motion: AV2-like tracks, fragments and categories."""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.sample.ground import Ground
from smartpretrain.convert.sample.scene import STATIC_OBJECT_TYPES, SceneAgent
from smartpretrain.convert.sample.traffic import RawMotion


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs as (start, stop) half-open intervals."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _time_derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """Time derivative along axis 0: central differences inside, one-sided at the ends (as np.gradient)."""
    out = np.empty_like(x)
    out[1:-1] = (x[2:] - x[:-2]) / (2.0 * dt)
    out[0] = (x[1] - x[0]) / dt
    out[-1] = (x[-1] - x[-2]) / dt
    return out


def observe(
    rng: np.random.Generator, raws: list[RawMotion], ground: Ground, num_steps: int, current_step: int, dt: float
) -> list[SceneAgent]:
    """Turn raw motion into AV2-like tracks: sensor range, occlusion gaps, new ids after gaps, categories."""
    ego = next(r for r in raws if r.role == "ego")
    range_dyn, range_ped = float(rng.uniform(75.0, 110.0)), float(rng.uniform(35.0, 60.0))
    min_len = min(10, num_steps)
    pieces: list[tuple[RawMotion, int, int]] = []
    for raw in raws:
        if raw.role:
            pieces.append((raw, 0, num_steps))
            continue
        dist = np.hypot(*(raw.xy - ego.xy).T)
        reach = range_ped if raw.object_type == "pedestrian" or raw.static else range_dyn
        seen = raw.exists & (dist <= reach)
        for a, b in _runs(seen):
            spans = [(a, b)]
            if b - a > 3 * min_len and rng.random() < 0.3:  # an occlusion: the tracker starts a new id after it
                cut = int(rng.integers(a + min_len, b - min_len))
                spans = [(a, cut), (min(cut + int(rng.integers(3, 15)), b), b)]
            pieces += [(raw, x, y) for x, y in spans if y - x >= min_len]
    non_role = [p for p in pieces if not p[0].role]
    if len(pieces) > 60:  # keep scenes AV2-sized: drop the shortest fragments
        non_role.sort(key=lambda p: p[2] - p[1], reverse=True)
        non_role = non_role[: 60 - (len(pieces) - len(non_role))]
    pieces = [p for p in pieces if p[0].role] + non_role
    pieces.sort(key=lambda p: (p[1], p[0].role == "ego"))

    next_id = int(rng.integers(100_000, 990_000))
    agents: list[SceneAgent] = []
    motion: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for raw, a, b in pieces:
        valid = np.zeros(num_steps, dtype=bool)
        valid[a:b] = True
        if id(raw) not in motion:  # one raw agent can give several tracks
            vel = np.zeros_like(raw.xy) if raw.static else _time_derivative(raw.xy, dt)
            motion[id(raw)] = (ground.lift(raw.xy), vel, np.angle(np.exp(1j * raw.heading)))
        pos, vel, heading = motion[id(raw)]
        complete = bool(valid.all())
        if raw.role == "ego":
            track_id, category = "AV", 1
        else:
            track_id = str(next_id)
            next_id += int(rng.integers(1, 12))
            if raw.role == "focal":
                category = 3
            elif raw.object_type in STATIC_OBJECT_TYPES or not complete:
                category = 0
            else:
                near = float(np.hypot(*(raw.xy[current_step] - ego.xy[current_step]))) < 30.0
                category = 2 if near and rng.random() < 0.6 else 1
        mask = valid[:, None]
        agents.append(
            SceneAgent(
                track_id=track_id,
                object_type=raw.object_type,
                category=category,
                is_ego=raw.role == "ego",
                is_focal=raw.role == "focal",
                position=np.where(mask, pos, 0.0),
                heading=np.where(valid, heading, 0.0),
                velocity=np.where(mask, vel, 0.0),
                valid=valid,
                size=raw.size.astype(np.float64),
            )
        )
    agents.sort(key=lambda ag: ag.track_id)
    return agents
