"""A plain, backbone-agnostic collate of WindowPairs: pads agents per scenario into dense torch tensors.

Enough to test the pair pipeline and benchmark it; each backbone's own `featurize`/`collate` replaces it later.
Anchor and target windows are padded separately (they keep different agent sets); a training agent is found in
the dense tensors by (`train_batch`, `anchor_index`) and (`train_batch`, `target_index`), or by the flat indices
into [B * A_max] that are given too.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.data.views import WindowPair


def _pad_windows(windows: Sequence[Scenario], history: int) -> dict[str, torch.Tensor]:
    """Stack windows into [B, A_max, H, ...] arrays; padded agents have `agent_mask` False and all-zero data.

    One assignment per window and array: concatenating first and scattering costs a second pass over the data.
    Positions go in as separate x and y planes: copying `position[..., :2]` in one assignment makes numpy run
    an inner loop of two elements per step, several times slower than two loops along the steps.
    """
    counts = [len(w.track_id) for w in windows]
    batch, a_max = len(windows), max(counts)
    position = np.zeros((batch, a_max, history, 2), dtype=np.float32)
    heading = np.zeros((batch, a_max, history), dtype=np.float32)
    velocity = np.zeros((batch, a_max, history, 2), dtype=np.float32)
    valid = np.zeros((batch, a_max, history), dtype=bool)
    agent_mask = np.arange(a_max) < np.array(counts)[:, None]
    agent_type = np.zeros((batch, a_max), dtype=np.int64)
    x, y = position[..., 0], position[..., 1]
    for b, w in enumerate(windows):
        n = counts[b]
        xyz = w.position
        x[b, :n] = xyz[..., 0]
        y[b, :n] = xyz[..., 1]
        heading[b, :n] = w.heading
        velocity[b, :n] = w.velocity
        valid[b, :n] = w.valid
        agent_type[b, :n] = w.agent_type
    arrays = {"position": position, "heading": heading, "velocity": velocity, "valid": valid,
              "agent_mask": agent_mask, "agent_type": agent_type}
    return {name: torch.from_numpy(value) for name, value in arrays.items()}


def collate_pairs(pairs: Sequence[WindowPair]) -> dict[str, torch.Tensor | list[str]]:
    """Collate pairs of one history length H into a dict of tensors.

    Keys: `anchor_*` / `target_*` for position [B, A, H, 2], heading [B, A, H], velocity [B, A, H, 2], valid
    [B, A, H], agent_mask [B, A], agent_type [B, A] (A = that side's A_max); per training agent (N in the batch):
    `train_batch`, `anchor_index`, `target_index`, `anchor_flat`, `target_flat` [N] int64, `recon_target`
    [N, H, 2] float32, `gap` [N] int64 (t' - t in steps); per scenario: `dt` [B] float32, `scenario_id` list.
    """
    if not pairs:
        raise ValueError("cannot collate an empty list of pairs")
    history = pairs[0].history
    if any(p.history != history for p in pairs):
        raise ValueError(f"all pairs of a batch need the same history, got {sorted({p.history for p in pairs})}")
    out: dict[str, torch.Tensor | list[str]] = {}
    for side in ("anchor", "target"):
        for name, value in _pad_windows([getattr(p, side) for p in pairs], history).items():
            out[f"{side}_{name}"] = value
    # Fresh arrays throughout: `astype(..., copy=False)` keeps them instead of copying once more.
    counts = np.array([len(p.train_track_ids) for p in pairs], dtype=np.int64)
    train_batch = np.repeat(np.arange(len(pairs), dtype=np.int64), counts)
    anchor_index = np.concatenate([p.anchor_index for p in pairs]).astype(np.int64, copy=False)
    target_index = np.concatenate([p.target_index for p in pairs]).astype(np.int64, copy=False)
    out["train_batch"] = torch.from_numpy(train_batch)
    out["anchor_index"] = torch.from_numpy(anchor_index)
    out["target_index"] = torch.from_numpy(target_index)
    out["anchor_flat"] = torch.from_numpy(train_batch * out["anchor_agent_mask"].shape[1] + anchor_index)
    out["target_flat"] = torch.from_numpy(train_batch * out["target_agent_mask"].shape[1] + target_index)
    recon = np.concatenate([p.recon_target for p in pairs]).astype(np.float32, copy=False)
    out["recon_target"] = torch.from_numpy(recon)
    out["gap"] = torch.from_numpy(np.repeat(np.array([p.gap for p in pairs], dtype=np.int64), counts))
    # numpy rounds each float to float32 as torch.tensor does, and skips torch's slower parsing of a list.
    out["dt"] = torch.from_numpy(np.array([p.anchor.dt for p in pairs], dtype=np.float32))
    out["scenario_id"] = [p.anchor.scenario_id for p in pairs]
    return out
