"""All three probes of one encoder on a held-out set, as one dict of scalars (what metrics.csv and the CLI show)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones.base import AgentIndex, Backbone
from smartpretrain.train.data.pair_batch import collate_pair_batch
from smartpretrain.train.probe.health import effective_rank, mean_pairwise_cosine
from smartpretrain.train.probe.heldout import HeldOutSet
from smartpretrain.train.probe.linear import ProbeTargets, linear_probe
from smartpretrain.train.probe.retrieval import RetrievalCounts, retrieval_counts


def _chunks(items: Sequence[Any], size: int) -> list[Sequence[Any]]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _encode(backbone: Backbone, batch: Any, device: torch.device) -> torch.Tensor:
    return backbone.encode(backbone.to_device(batch, device)).float().cpu()


def probe_targets(index: AgentIndex, scenarios: Sequence[Scenario], heldout: HeldOutSet,
                  first_scene: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For the rows of a downstream batch that can be probed (observed at the current step and before it, and at
    every horizon): (rows [M], truth [M, K, 2], constant velocity [M, K, 2], scene [M]) in each agent's frame
    (origin at its current position, x along the heading `index` gives it: the backbone's own frame). The velocity
    is the one between the agent's last two observed steps up to the current one: nothing after it."""
    rows, truth, cv, scene = [], [], [], []
    lookups = [{tid: r for r, tid in enumerate(s.track_id)} for s in scenarios]
    headings = index.heading.double().cpu().numpy()
    for i, (b, tid) in enumerate(zip(index.scene.tolist(), index.track_id)):
        s = scenarios[b]
        r = lookups[b].get(tid)
        c = s.current_step
        ks = np.array(heldout.horizon_steps(s))
        steps = c + ks
        if r is None or not s.valid[r, c] or steps[-1] >= s.num_native_steps or not s.valid[r, steps].all():
            continue
        seen = np.flatnonzero(s.valid[r, :c])
        if seen.size == 0:
            continue
        xy = s.position[r, :, :2].astype(np.float64)
        velocity = (xy[c] - xy[seen[-1]]) / (c - seen[-1])
        cos, sin = np.cos(headings[i]), np.sin(headings[i])
        rotation = np.array([[cos, sin], [-sin, cos]])  # scene -> agent frame
        rows.append(i)
        truth.append((xy[steps] - xy[c]) @ rotation.T)
        cv.append((ks[:, None] * velocity[None, :]) @ rotation.T)
        scene.append(first_scene + b)
    k = len(heldout.horizons_s)
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, k, 2)), np.zeros((0, k, 2)), np.zeros(0, np.int64)
    return np.array(rows), np.stack(truth), np.stack(cv), np.array(scene)


@torch.no_grad()
def run_probes(backbone: Backbone, heldout: HeldOutSet, device: torch.device | str = "cpu",
               batch_size: int = 32) -> dict[str, float]:
    """Retrieval (batches of `batch_size` pairs: chance depends on it), the linear probe and the health of
    `backbone`'s `encode`, in eval mode and full precision; the backbone's mode is restored after."""
    device = torch.device(device)
    was_training = backbone.training
    backbone.eval()
    try:
        counts = RetrievalCounts()
        for chunk in _chunks(heldout.pairs, batch_size):
            batch = collate_pair_batch(backbone, chunk)
            anchor, target = _encode(backbone, batch.anchor, device), _encode(backbone, batch.target, device)
            counts = counts.add(retrieval_counts(anchor[batch.anchor_rows], target, batch.target_rows))
        embeddings, parts = [], []
        for n, chunk in enumerate(_chunks(heldout.scenarios, batch_size)):
            batch = backbone.collate([backbone.featurize(s) for s in chunk])
            encoded = _encode(backbone, batch, device)
            embeddings.append(encoded)
            rows, truth, cv, scene = probe_targets(backbone.agent_index(batch), chunk, heldout, n * batch_size)
            parts.append((encoded[torch.from_numpy(rows)].double().numpy(), truth, cv, scene))
    finally:
        backbone.train(was_training)
    out: dict[str, float] = dict(counts.rates())
    if parts:
        targets = ProbeTargets(*(np.concatenate([p[i] for p in parts]) for i in range(4)))
        out.update(linear_probe(targets, heldout.horizons_s))
    if embeddings:
        every = torch.cat(embeddings)
        out.update({"effective_rank": effective_rank(every), "embed_dim": float(every.shape[1]),
                    "mean_pairwise_cos": mean_pairwise_cosine(every), "health_agents": float(every.shape[0])})
    return out
