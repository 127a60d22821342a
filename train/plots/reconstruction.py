"""A picture of what pre-training learned, like the paper's appendix: window t, the true window t', and the
reconstruction of window t' decoded from window t, for the training agents of one scenario.

The pair is the one the run itself drew for that scenario in epoch 0 (`pair_rng(seed, 0, scenario)`), so the
picture shows a real training example. Reconstructions are in each agent's frame at the anchor's last step; they
are mapped back to the scene frame with that pose before drawing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from smartpretrain.schema import Scenario
from smartpretrain.schema.enums import PolylineType
from smartpretrain.train.data.pair_batch import collate_pair_batch
from smartpretrain.train.data.pairs import pair_rng
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.data.views import WindowPair, draw_window_starts, pair_at
from smartpretrain.train.frames import to_scene_frame
from smartpretrain.train.runtime.run_folder import load_checkpoint
from smartpretrain.train.ssl import OBJECTIVE as SMARTPRETRAIN
from smartpretrain.train.tasks.configs import PretrainConfig


def find_scenario(shards: list[str], scenario_id: str | None, history: int | None = None) -> Scenario:
    """The scenario with this id in the shard sets (local or remote), or an error listing a few ids. Without an
    id: the first scenario long enough for two windows of `history` steps."""
    stream = ShardStream(shards, shuffle_buffer=1)
    seen: list[str] = []
    for scenario in stream:
        if scenario.scenario_id == scenario_id:
            return scenario
        if scenario_id is None and (history is None or scenario.num_native_steps >= 2 * history):
            return scenario
        if len(seen) < 5:
            seen.append(scenario.scenario_id)
    raise KeyError(f"scenario {scenario_id!r} is not in {shards} (ids there look like {', '.join(seen)})")


def reconstruction_pair(run: Path, scenario: Scenario) -> tuple[WindowPair, np.ndarray, np.ndarray]:
    """The run's epoch-0 pair of `scenario`, the decoded window t' [N, H, 2] in the scene frame, and the true
    window t' of the same N agents."""
    config = PretrainConfig.from_run(run)
    if config.objective != SMARTPRETRAIN.name:
        raise ValueError(f"{run} was pre-trained with --objective {config.objective}: show-reconstruction draws "
                         f"SmartPretrain's window reconstruction (TRL)")
    options = config.objective_settings()
    if not options["trl"]:
        raise ValueError(f"{run} was pre-trained with --no-trl: it has no reconstruction decoder to show")
    backbone = config.backbone()
    model = config.trained_module(backbone)
    model.load_state_dict(load_checkpoint(run)["model"])
    model.eval()
    history = backbone.history_steps
    starts = draw_window_starts(scenario.num_native_steps, history, pair_rng(config.seed, 0, scenario),
                                ordered=options["ordered"], sampling=options["pair_sampling"])
    pair = None if starts is None else pair_at(scenario, starts[0], starts[1], history)
    if pair is None:
        raise ValueError(f"scenario {scenario.scenario_id} gives no window pair for H={history}")
    batch = collate_pair_batch(backbone, [pair])
    with torch.no_grad():
        local = model.reconstruct(batch).numpy()
    rows = {tid: i for i, tid in enumerate(pair.train_track_ids)}
    keep = [rows[tid] for tid in batch.track_ids]
    index = backbone.agent_index(batch.anchor)  # the reconstruction is in the backbone's frame (data/pair_batch.py)
    origin = index.origin[batch.anchor_rows].double().numpy()
    heading = index.heading[batch.anchor_rows].double().numpy()
    truth = pair.target.position[pair.target_index[keep], :, :2].astype(np.float64)
    return pair, to_scene_frame(local, origin, heading), truth


def draw(pair: WindowPair, recon: np.ndarray, out: Path, title: str = "") -> Path:
    """Map lanes (grey), window t (blue), true window t' (green), reconstruction of t' (red, dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenario = pair.anchor
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    for m in range(scenario.num_polylines):
        if scenario.polyline_type[m] == PolylineType.LANE_CENTERLINE:
            xy = scenario.polyline(m)[:, :2]
            ax.plot(xy[:, 0], xy[:, 1], color="0.82", linewidth=0.8, zorder=1)
    anchor_xy = pair.anchor.position[pair.anchor_index, :, :2]
    target_xy = pair.target.position[pair.target_index, :, :2]
    for i in range(len(pair.anchor_index)):
        ax.plot(anchor_xy[i, :, 0], anchor_xy[i, :, 1], color="tab:blue", linewidth=1.6, zorder=3,
                label="window t" if i == 0 else None)
        ax.plot(target_xy[i, :, 0], target_xy[i, :, 1], color="tab:green", linewidth=1.6, zorder=3,
                label="true window t'" if i == 0 else None)
    for i in range(len(recon)):
        ax.plot(recon[i, :, 0], recon[i, :, 1], color="tab:red", linestyle="--", linewidth=1.4, zorder=4,
                label="reconstruction of t'" if i == 0 else None)
    points = np.concatenate([anchor_xy.reshape(-1, 2), target_xy.reshape(-1, 2)])
    center, span = points.mean(axis=0), max(30.0, float(np.ptp(points, axis=0).max()) * 0.6 + 10)
    ax.set_xlim(center[0] - span, center[0] + span)
    ax.set_ylim(center[1] - span, center[1] + span)
    ax.set_aspect("equal")
    ax.legend(loc="upper right")
    ax.set_title(title or f"{scenario.dataset} {scenario.scenario_id}: t={pair.start}, t'={pair.target_start}, "
                          f"H={pair.history}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
