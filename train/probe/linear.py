"""Linear probe of the future: a ridge regression from the embedding to the agent's displacement at +1, +2, +3 s.

Closed form, no training loop, cross-validated by scene (folds never split a scenario), the ridge strength chosen
from a fixed grid by the pooled held-out error. Its error is compared with constant velocity on the same agents and
horizons: the fraction of constant-velocity error the probe removes says whether the embedding holds more about
the future than the last velocity does (negative: less).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RIDGE_GRID = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)  # times the number of fitted rows (features standardised)
FOLDS = 5


@dataclass
class ProbeTargets:
    """Per probed agent: its embedding, its true displacement and the constant-velocity one at each horizon, in
    its own frame ([M, D], [M, K, 2], [M, K]), and its scene (the fold key)."""

    embeddings: np.ndarray
    truth: np.ndarray
    constant_velocity: np.ndarray
    scene: np.ndarray


def _ridge_fit(x: np.ndarray, y: np.ndarray, strength: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                         np.ndarray]:
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale[scale < 1e-12] = 1.0
    z = (x - mean) / scale
    y_mean = y.mean(axis=0)
    gram = z.T @ z + strength * len(z) * np.eye(z.shape[1])
    weights = np.linalg.solve(gram, z.T @ (y - y_mean))
    return mean, scale, weights, y_mean


def _errors(prediction: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean error per agent and horizon [M, K] of flat [M, 2K] predictions."""
    return np.linalg.norm(prediction.reshape(truth.shape) - truth, axis=-1)


def linear_probe(targets: ProbeTargets, horizons_s: tuple[float, ...]) -> dict[str, float]:
    """Cross-validated ridge probe vs constant velocity; {} when there are too few scenes to hold any out."""
    x = targets.embeddings.astype(np.float64)
    y = targets.truth.reshape(len(x), -1).astype(np.float64)
    scenes = np.unique(targets.scene)
    if len(scenes) < 2 or len(x) < 4:
        return {}
    fold_of_scene = {s: i % min(FOLDS, len(scenes)) for i, s in enumerate(scenes)}
    fold = np.array([fold_of_scene[s] for s in targets.scene])
    best: np.ndarray | None = None
    best_strength = RIDGE_GRID[0]
    for strength in RIDGE_GRID:
        errors = np.zeros(targets.truth.shape[:2])
        for k in np.unique(fold):
            held = fold == k
            mean, scale, weights, y_mean = _ridge_fit(x[~held], y[~held], strength)
            errors[held] = _errors(((x[held] - mean) / scale) @ weights + y_mean, targets.truth[held])
        if best is None or errors.mean() < best.mean():
            best, best_strength = errors, strength
    assert best is not None
    cv = np.linalg.norm(targets.constant_velocity - targets.truth, axis=-1)
    out = {"probe_ade": float(best.mean()), "cv_ade": float(cv.mean()),
           "probe_cv_error_removed": float(1.0 - best.mean() / max(cv.mean(), 1e-12)),
           "probe_agents": float(len(x)), "probe_ridge": best_strength}
    for i, h in enumerate(horizons_s):
        out[f"probe_de_{h:g}s"] = float(best[:, i].mean())
        out[f"cv_de_{h:g}s"] = float(cv[:, i].mean())
    return out
