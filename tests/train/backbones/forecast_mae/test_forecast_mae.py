"""Forecast-MAE backbone: the official parameter count, neighbourhood attention against NATTEN's index formulas,
lane pieces against a direct resampling, forward/backward on each dataset, the focal frame (choice, features that
stay when the scene rotates and shifts), and the loss against a direct re-computation (the contract every family
keeps — no leak, SE(2) invariance, pure encode, learning, the CLI — is ../test_backbone_contract.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scene_transforms import transformed
from smartpretrain.convert.argoverse1.city_map import map_fingerprint
from smartpretrain.convert.argoverse1.read import read_scenario as read_av1
from smartpretrain.convert.argoverse1.write import write_sample as write_av1
from smartpretrain.convert.argoverse2.read import read_scenario as read_av2
from smartpretrain.convert.argoverse2.write import write_sample as write_av2
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.waymo.discover import discover as discover_womd
from smartpretrain.convert.waymo.read import read_scenario as read_womd
from smartpretrain.convert.waymo.write import write_sample as write_womd
from smartpretrain.schema import PolylineType, Scenario
from smartpretrain.train.backbones import Backbone, build
from smartpretrain.train.backbones.base import MaskedTokenBackbone
from smartpretrain.train.backbones.forecast_mae.features import choose_focal
from smartpretrain.train.backbones.forecast_mae.lanes import lane_pieces
from smartpretrain.train.backbones.forecast_mae.neighborhood_attention import NeighborhoodAttention1D
from smartpretrain.train.data.views import window

OFFICIAL_PARAMETERS = 1_923_357  # the official ModelForecast at dim 128, depth 4, 8 heads, F = 60


@pytest.fixture(scope="module")
def av2(tmp_path_factory: pytest.TempPathFactory) -> list[Scenario]:
    folder = tmp_path_factory.mktemp("fmae-av2") / "train"
    config = ConvertConfig("argoverse2", track_filter="all")
    return [read_av2(p, "train", config)[0] for p in write_av2(folder, 2, 11, progress=False)]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory, av2: list[Scenario]) -> dict[str, list[Scenario]]:
    root = tmp_path_factory.mktemp("fmae-all")
    av1 = write_av1(root / "av1", 2, 5, progress=False)
    config = ConvertConfig("argoverse1", track_filter="all", map_dir=str(root / "av1" / "maps"),
                           map_fingerprint=map_fingerprint(root / "av1" / "maps"))
    write_womd(root / "womd" / "training", 2, 5, progress=False)
    womd = [read_womd(item, "training", ConvertConfig("waymo", track_filter="all"))[0]
            for item in discover_womd(root / "womd" / "training")["training"]]
    return {"argoverse2": av2, "argoverse1": [read_av1(p, "train", config)[0] for p in av1], "waymo": womd}


@pytest.fixture(scope="module")
def model() -> Backbone:
    torch.manual_seed(0)
    return build("forecast_mae32").eval()


# --- size and layers -------------------------------------------------------------------------------------------

def test_parameter_count_matches_official() -> None:
    net = build("forecast_mae")
    count = sum(p.numel() for p in net.parameters())
    print(f"forecast_mae: {count:,} parameters ({OFFICIAL_PARAMETERS:,} official)")
    assert abs(count - OFFICIAL_PARAMETERS) <= 0.01 * OFFICIAL_PARAMETERS
    assert isinstance(net, Backbone) and isinstance(net, MaskedTokenBackbone)
    assert (net.history_steps, net.future_steps, net.num_modes, net.embed_dim) == (50, 60, 6, 128)
    keys = set(net.encoder_state_dict())
    assert keys and not any(k.startswith(("decoder.", "dense_predictor.")) for k in keys)
    assert any(k.startswith("blocks.3.") for k in keys) and any(k.startswith("hist_embed.") for k in keys)
    net.enable_future_tokens()  # the MAE's future embedding is not part of the forecasting model or its encoder
    assert not any(k.startswith("future_embed.") for k in net.encoder_state_dict())
    assert any(k.startswith("future_embed.") for k in net.token_state_dict())


def natten_reference(layer: NeighborhoodAttention1D, x: torch.Tensor) -> torch.Tensor:
    """NATTEN's 1-D neighbourhood attention written from its CPU kernels' index functions (dilation 1):
    window start max(i - NS, 0) + (i + NS >= L)(L - i - NS - 1), bias start NS + (i < NS)(NS - i) +
    (i + NS >= L)(L - i - 1 - NS), one query and key at a time."""
    batch, length, channels = x.shape
    k, ns, heads = layer.kernel_size, layer.kernel_size // 2, layer.num_heads
    d = channels // heads
    qkv = layer.qkv(x).view(batch, length, 3, heads, d)
    out = torch.zeros(batch, length, heads, d, dtype=x.dtype)
    for i in range(length):
        start = max(i - ns, 0) + (i + ns >= length) * (length - i - ns - 1)
        pb = ns + (i < ns) * (ns - i) + (i + ns >= length) * (length - i - 1 - ns)
        for h in range(heads):
            q = qkv[:, i, 0, h] * d ** -0.5
            logits = torch.stack([(q * qkv[:, start + j, 1, h]).sum(-1) + layer.rpb[h, pb + j] for j in range(k)], -1)
            weights = logits.softmax(-1)
            out[:, i, h] = sum(weights[:, j, None] * qkv[:, start + j, 2, h] for j in range(k))
    return layer.proj(out.reshape(batch, length, channels))


@pytest.mark.parametrize("kernel, length", [(3, 9), (5, 13), (5, 5), (5, 3)])
def test_neighborhood_attention_matches_natten_formulas(kernel: int, length: int) -> None:
    torch.manual_seed(1)
    layer = NeighborhoodAttention1D(16, 4, kernel).double()
    with torch.no_grad():
        layer.rpb.normal_()  # a visible bias, so a wrong offset shows
    x = torch.randn(3, length, 16, dtype=torch.float64)
    if length >= kernel:
        torch.testing.assert_close(layer(x), natten_reference(layer, x), atol=1e-10, rtol=0)
    else:  # NATTEN pads a short sequence with zero inputs on the right to the kernel size, then cuts back
        padded = torch.cat([x, x.new_zeros(3, kernel - length, 16)], dim=1)
        torch.testing.assert_close(layer(x), natten_reference(layer, padded)[:, :length], atol=1e-10, rtol=0)


def test_lane_pieces_resample_each_centreline_by_arc_length(av2: list[Scenario]) -> None:
    scenario = av2[0]
    pieces = lane_pieces(scenario, 20, 30.0)
    expected = []
    for index in np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE):
        xy = scenario.polyline(index)[:, :2].astype(np.float64)
        if len(xy) == 0:
            continue
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        n = max(1, math.ceil(s[-1] / 30.0 - 1e-9))
        for j in range(n):
            at = np.linspace(j * s[-1] / n, (j + 1) * s[-1] / n, 20)
            expected.append(np.stack([np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])], -1))
    assert pieces.shape == (len(expected), 20, 2) and len(expected) > 20
    np.testing.assert_allclose(pieces, np.stack(expected), atol=1e-6)
    lengths = np.hypot(*np.diff(pieces, axis=1).transpose(2, 0, 1)).sum(axis=1)
    assert lengths.max() <= 30.0 + 1e-6


# --- data and model on every dataset --------------------------------------------------------------------------

@pytest.mark.parametrize("dataset", ["argoverse2", "argoverse1", "waymo"])
def test_forward_backward_on_each_dataset(dataset: str, datasets: dict[str, list[Scenario]]) -> None:
    torch.manual_seed(0)
    scenes = datasets[dataset]
    future = scenes[0].num_native_steps - scenes[0].current_step - 1
    net = build("forecast_mae32", future_steps=future).train()
    batch = net.collate([net.featurize(s) for s in scenes])
    assert int(batch.focal.sum()) == len(scenes)
    assert bool(net.has_labels(batch).any())
    prediction = net(batch)
    assert prediction.trajectories.shape == (batch.num_agents, 6, future, 2)
    loss = net.loss(batch, prediction)
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 0
    grads = {n for n, p in net.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert any(n.startswith("hist_embed.") for n in grads) and any(n.startswith("lane_embed.") for n in grads)
    assert any(n.startswith("decoder.") for n in grads) and any(n.startswith("dense_predictor.") for n in grads)


def test_focal_frame_features_stay_when_the_scene_rotates_and_shifts(model: Backbone, av2: list[Scenario]) -> None:
    """Every feature is in the focal frame, which turns with the scene (the contract checks the model's outputs)."""
    angle = 2.3
    base = model.collate([model.featurize(av2[0])])
    moved = model.collate([model.featurize(transformed(av2[0], angle, (37.0, -12.5)))])
    assert base.track_id == moved.track_id and base.lane_points.shape == moved.lane_points.shape
    for name in ("x", "positions", "center", "angle", "y", "lane_points", "lane_center"):
        torch.testing.assert_close(getattr(base, name), getattr(moved, name), atol=2e-3, rtol=0)
    assert not torch.allclose(base.origin, moved.origin, atol=1.0)  # the scene did move
    heading_change = (moved.frame_heading - base.frame_heading - angle + math.pi) % (2 * math.pi) - math.pi
    assert heading_change.abs().max() < 1e-4


def test_features_in_the_focal_frame(model: Backbone, av2: list[Scenario]) -> None:
    scene = av2[0]
    sample = model.featurize(scene)
    focal_row = int(np.flatnonzero(scene.is_focal)[0])
    c = scene.current_step
    assert sample.track_id[int(np.flatnonzero(sample.focal.numpy())[0])] == scene.track_id[focal_row]
    theta = float(scene.heading[focal_row, c])
    origin = scene.position[focal_row, c, :2].astype(np.float64)
    rot = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    i = int(np.flatnonzero(sample.focal.numpy())[0])
    np.testing.assert_allclose(sample.center[i].numpy(), 0.0, atol=1e-4)
    np.testing.assert_allclose(sample.frame_heading.numpy(), theta, atol=1e-6)
    # another agent, observed now: its history positions and its future relative to its own current position
    j = next(k for k in range(sample.num_agents) if not sample.focal[k] and sample.current_valid[k]
             and sample.y_valid[k].all())
    row = scene.track_id.index(sample.track_id[j])
    hist = (scene.position[row, c - 49:c + 1, :2].astype(np.float64) - origin) @ rot.T
    np.testing.assert_allclose(sample.positions[j].numpy(), hist, atol=1e-3)
    np.testing.assert_allclose(sample.x[j, 1:].numpy(), np.diff(hist, axis=0), atol=1e-3)
    future = (scene.position[row, c + 1:c + 61, :2].astype(np.float64) - scene.position[row, c, :2]) @ rot.T
    np.testing.assert_allclose(sample.y[j].numpy(), future, atol=1e-3)
    speed = np.hypot(*scene.velocity[row, c - 49:c + 1].T)
    np.testing.assert_allclose(sample.speed_diff[j, 1:].numpy(), np.diff(speed), atol=1e-4)
    index = model.agent_index(model.collate([sample]))
    np.testing.assert_allclose(index.origin[j].numpy(), scene.position[row, c, :2], atol=1e-4)


def test_focal_choice_falls_back_causally(av2: list[Scenario]) -> None:
    scene = av2[0]
    rows = np.arange(scene.num_agents)
    valid = scene.valid[:, :50].copy()
    focal, ego = int(np.flatnonzero(scene.is_focal)[0]), int(np.flatnonzero(scene.is_ego)[0])
    assert choose_focal(scene, rows, valid) == focal
    valid[focal, -1] = False  # focal not observed at the current step: the ego
    assert choose_focal(scene, rows, valid) == ego
    valid[ego, -1] = False  # neither: the agent observed now with the most observed steps
    now = np.flatnonzero(valid[:, -1])
    assert choose_focal(scene, rows, valid) == now[np.argmax(valid[now].sum(axis=1))]
    valid[:, -1] = False  # nobody observed now: the one observed latest
    assert valid[choose_focal(scene, rows, valid), -2]


def test_loss_matches_a_direct_recomputation(model: Backbone, av2: list[Scenario]) -> None:
    torch.manual_seed(3)
    batch = model.collate([model.featurize(s) for s in av2])
    with torch.no_grad():
        prediction = model(batch)
        loss = model.loss(batch, prediction)
    traj, logits, y, valid = (prediction.trajectories.double(), prediction.logits.double(), batch.y.double(),
                              batch.y_valid)
    reg, cls, others, n_focal, n_other = 0.0, 0.0, [], 0, 0
    for i in range(batch.num_agents):
        if not batch.future_ok[i]:
            continue
        if batch.focal[i]:
            errors = [sum(float((traj[i, k, t] - y[i, t]).norm()) for t in range(y.shape[1]) if valid[i, t])
                      for k in range(traj.shape[1])]
            best = int(np.argmin(errors))
            d = (traj[i, best] - y[i])[valid[i]].abs()
            reg += float(torch.where(d < 1, 0.5 * d**2, d - 0.5).mean())
            cls += float(-torch.log_softmax(logits[i], -1)[best])
            n_focal += 1
        else:
            d = (traj[i, 0] - y[i])[valid[i]].abs()
            others.append(torch.where(d < 1, 0.5 * d**2, d - 0.5).flatten())
            n_other += 1
    assert n_focal == 2 and n_other > 5
    # the official means: the focal terms over the batch's focal agents (each fully observed here), the dense one
    # over all valid entries of all other agents together
    expected = reg / n_focal + cls / n_focal + float(torch.cat(others).mean())
    assert loss.item() == pytest.approx(expected, rel=1e-4)
    # non-focal agents: one trajectory, all probability on it
    other = int(np.flatnonzero(~batch.focal.numpy())[0])
    assert torch.equal(prediction.trajectories[other, 0], prediction.trajectories[other, 5])
    assert float(prediction.probabilities[other, 0]) > 1 - 1e-6


def test_short_history_presets_build(av2: list[Scenario]) -> None:
    net = build("forecast_mae32", history_steps=10, future_steps=30)
    batch = net.collate([net.featurize(window(av2[1], 20, 10))])
    assert net(batch).trajectories.shape[2] == 30
    with pytest.raises(ValueError, match="divisible"):
        build("forecast_mae", embed_dim=130)



def test_ssl_windows_pair_by_track_id_across_focal_frames(model: Backbone, av2: list[Scenario]) -> None:
    """Two windows normalised to different frame agents (the focal track hidden at the anchor's last step, so the
    anchor's frame is the ego's): agents pair by track id and the reconstruction target is in the anchor's
    Prediction frame (the agent's last observed position, the anchor's focal heading)."""
    from smartpretrain.train.data.pair_batch import collate_pair_batch
    from smartpretrain.train.data.views import pair_at

    scene = av2[0]
    focal = int(np.flatnonzero(scene.is_focal)[0])
    valid = scene.valid.copy()
    valid[focal, 49] = False  # the anchor window is steps 0..49: its last step loses the focal track
    position = scene.position.copy()
    position[focal, 49] = 0.0
    pair = pair_at(scene.replace(valid=valid, position=position), 0, 55, 50)
    batch = collate_pair_batch(model, [pair])
    anchor, target = batch.anchor, batch.target
    ego = scene.track_id[int(np.flatnonzero(scene.is_ego)[0])]
    assert anchor.track_id[int(np.flatnonzero(anchor.focal.numpy())[0])] == ego
    assert target.track_id[int(np.flatnonzero(target.focal.numpy())[0])] == scene.track_id[focal]
    assert [anchor.track_id[r] for r in batch.anchor_rows] == batch.track_ids
    assert [target.track_id[r] for r in batch.target_rows] == batch.track_ids
    assert batch.num_agents > 3 and scene.track_id[focal] not in batch.track_ids
    theta = float(anchor.frame_heading[0])
    rot = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    for k, tid in enumerate(batch.track_ids):
        row = scene.track_id.index(tid)
        own = scene.position[row, 49, :2].astype(np.float64)  # training agents are valid on every step
        expected = (scene.position[row, 55:105, :2].astype(np.float64) - own) @ rot.T
        np.testing.assert_allclose(batch.recon_target[k].numpy(), expected, atol=1e-3)
