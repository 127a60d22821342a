"""HiVT backbone: official parameter counts, radius graphs against brute force, its label recipe, the agent index,
the lane spacing, and the history lengths of every dataset (the contract every family keeps — no leak, SE(2)
invariance, pure encode, learning, the CLI — is tests/train/backbones/test_backbone_contract.py).

Scenarios come from the AV2 sample generator (110 steps, current step 49), converted by the project's reader."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from smartpretrain.convert.argoverse2.read import read_scenario
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones import Backbone, build
from smartpretrain.train.backbones.hivt import HiVT
from smartpretrain.train.backbones.layers.graph import complete_graph, radius, radius_graph, segment_softmax
from smartpretrain.train.data.views import window

OFFICIAL = {"hivt64": 653_369, "hivt128": 2_559_993}  # AV1, H=20, F=30, K=6


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory: pytest.TempPathFactory) -> list[Scenario]:
    folder = tmp_path_factory.mktemp("av2") / "train"
    config = ConvertConfig("argoverse2", track_filter="all")
    return [read_scenario(path, "train", config)[0] for path in write_sample(folder, 2, 11, progress=False)]


@pytest.fixture(scope="module")
def model() -> HiVT:
    torch.manual_seed(0)
    return build("hivt64").eval()


# --- model size ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(OFFICIAL))
def test_parameter_counts_match_official(name: str) -> None:
    net = build(name)
    count = sum(p.numel() for p in net.parameters())
    encoder = sum(v.numel() for v in net.encoder_state_dict().values())
    print(f"{name}: {count:,} parameters ({OFFICIAL[name]:,} official), encoder {encoder:,}")
    assert abs(count - OFFICIAL[name]) <= 0.01 * OFFICIAL[name]
    assert isinstance(net, Backbone)
    keys = set(net.encoder_state_dict())
    assert keys and all(k.startswith(("local_encoder.", "global_interactor.")) for k in keys)
    assert not any(k.startswith("decoder.") for k in keys)


# --- graphs ----------------------------------------------------------------------------------------------------

def brute_force(src: torch.Tensor, dst: torch.Tensor, r: float, sb: torch.Tensor, db: torch.Tensor,
                sm: torch.Tensor, dm: torch.Tensor) -> set[tuple[int, int]]:
    edges = set()
    for j in range(src.shape[0]):
        for i in range(dst.shape[0]):
            if sb[j] == db[i] and sm[j] and dm[i] and float(((src[j] - dst[i]) ** 2).sum().sqrt()) < r:
                edges.add((j, i))
    return edges


def test_radius_graphs_match_brute_force() -> None:
    gen = torch.Generator().manual_seed(3)
    pos = torch.rand(60, 2, generator=gen) * 20
    batch = torch.randint(0, 3, (60,), generator=gen)  # unsorted on purpose
    mask = torch.rand(60, generator=gen) > 0.2
    got = set(map(tuple, radius_graph(pos, 6.0, batch, mask=mask).t().tolist()))
    want = {(j, i) for j, i in brute_force(pos, pos, 6.0, batch, batch, mask, mask) if j != i}
    assert got == want and len(want) > 50
    assert all(batch[j] == batch[i] and j != i for j, i in got)
    with_loops = set(map(tuple, radius_graph(pos, 6.0, batch, mask=mask, loop=True).t().tolist()))
    assert with_loops - got == {(i, i) for i in range(60) if mask[i]}

    lanes = torch.rand(80, 2, generator=gen) * 20
    lane_batch = torch.randint(0, 3, (80,), generator=gen)
    got = set(map(tuple, radius(lanes, pos, 5.0, lane_batch, batch, dst_mask=mask).t().tolist()))
    assert got == brute_force(lanes, pos, 5.0, lane_batch, batch, torch.ones(80, dtype=torch.bool), mask)

    full = set(map(tuple, complete_graph(batch, mask=mask).t().tolist()))
    assert full == {(j, i) for j in range(60) for i in range(60)
                    if j != i and batch[j] == batch[i] and mask[j] and mask[i]}
    assert radius(pos[:0], pos, 1.0).shape == (2, 0)


def test_segment_softmax_matches_dense() -> None:
    scores = torch.randn(7, 3)
    index = torch.tensor([2, 0, 2, 2, 0, 4, 2])
    out = segment_softmax(scores, index, 5)
    for node in (0, 2, 4):
        assert torch.allclose(out[index == node], scores[index == node].softmax(dim=0))


# --- features --------------------------------------------------------------------------------------------------

def test_labels_follow_hivts_recipe(model: HiVT, scenarios: list[Scenario]) -> None:
    """Agents with a valid future step and at least two observed history steps; a window has none."""
    down = model.featurize(scenarios[0])
    assert not down.y_valid[~down.current_valid].any()
    labelled = down.y_valid.any(dim=1) & (down.valid.sum(dim=1) >= 2)
    batch = model.collate([down])
    assert torch.equal(model.has_labels(batch), labelled) and labelled.any()
    assert not model.has_labels(model.collate([model.featurize(window(scenarios[0], 30, 20))])).any()
    target, valid = model.targets(batch)
    assert target.shape == (down.num_agents, model.future_steps, 2) and torch.equal(valid, down.y_valid)


def test_agent_index_names_rows(model: HiVT, scenarios: list[Scenario]) -> None:
    windows = [window(scenarios[0], 7, 20), window(scenarios[1], 61, 20)]
    batch = model.collate([model.featurize(w) for w in windows])
    index = model.agent_index(batch)
    assert index.track_id == windows[0].track_id + windows[1].track_id
    sizes = [w.num_agents for w in windows]
    assert index.scene.tolist() == [0] * sizes[0] + [1] * sizes[1]
    rows = [(w, r) for w in windows for r in range(w.num_agents)]
    current = torch.tensor([bool(w.valid[r, -1]) for w, r in rows])
    pose = torch.from_numpy(np.stack([w.position[r, -1, :2] for w, r in rows]))
    # HiVT's frame: the direction of the last displacement (here where both last steps are observed and it moved)
    step = np.stack([w.position[r, -1, :2].astype(np.float64) - w.position[r, -2, :2] for w, r in rows])
    moved = current & torch.tensor([bool(w.valid[r, -2]) for w, r in rows]) & torch.from_numpy(
        np.hypot(step[:, 0], step[:, 1]) > 0.01)
    heading = torch.from_numpy(np.arctan2(step[:, 1], step[:, 0])).float()
    assert moved.sum() > 5
    assert torch.equal(index.origin[current], pose[current])
    torch.testing.assert_close(index.heading[moved], heading[moved], atol=1e-5, rtol=0)
    with torch.no_grad():
        assert model.encode(batch).shape[0] == len(index.track_id)


# --- loss ------------------------------------------------------------------------------------------------------

def test_loss_is_zero_without_labels(model: HiVT, scenarios: list[Scenario]) -> None:
    batch = model.collate([model.featurize(window(scenarios[0], 0, 20))])
    loss = model.loss(batch, model.decode(batch, model.encode(batch)))
    assert loss.item() == 0.0 and loss.requires_grad


# --- every dataset's windows -----------------------------------------------------------------------------------

@pytest.mark.parametrize("history", [11, 20, 50])
def test_windows_of_any_history(scenarios: list[Scenario], history: int) -> None:
    torch.manual_seed(0)
    net = build("hivt64", history_steps=history).eval()
    samples = [net.featurize(window(s, 110 - history - 5, history)) for s in scenarios]
    assert all(s.x.shape[1] == history for s in samples)
    batch = net.collate(samples)
    with torch.no_grad():
        emb = net.encode(batch)
        pred = net.decode(batch, emb)
    assert emb.shape == (batch.num_agents, 64) and torch.isfinite(emb).all()
    assert pred.trajectories.shape == (batch.num_agents, 6, 30, 2)


def test_av1_like_downstream_sample(scenarios: list[Scenario]) -> None:
    """50 native steps, current step 19: 20 history steps and a 30-step label, as AV1."""
    av1 = window(scenarios[1], 40, 50).replace(current_step=19)
    net = build("hivt64").eval()
    sample = net.featurize(av1)
    assert sample.x.shape[1:] == (20, 2) and sample.y.shape[1:] == (30, 2)
    assert sample.y_valid[:, -1].any()
    batch = net.collate([sample, net.featurize(window(scenarios[0], 60, 20))])
    assert batch.num_scenes == 2
    with torch.no_grad():
        loss = net.loss(batch, net.decode(batch, net.encode(batch)))
    assert torch.isfinite(loss) and loss.item() > 0.0


@pytest.mark.parametrize("spacing", [3.0, 5.0])
def test_lane_spacing_chains_each_lane_from_end_to_end(scenarios: list[Scenario], spacing: float) -> None:
    from smartpretrain.schema.enums import PolylineType
    from smartpretrain.train.backbones.hivt.features import featurize

    scenario = scenarios[0]
    dense = featurize(scenario, 20, 30, local_radius=1e6)
    sparse = featurize(scenario, 20, 30, local_radius=1e6, lane_spacing_m=spacing)
    lanes = np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE)
    points = sum(len(scenario.polyline(m)) for m in lanes)
    assert len(dense.lane_vectors) == points - len(lanes)  # one vector per consecutive pair of points
    stride = round(spacing / scenario.map_spacing_m)
    assert len(sparse.lane_vectors) == sum(math.ceil((len(scenario.polyline(m)) - 1) / stride) for m in lanes)
    # chained vectors of each lane add up to its end minus its start (nothing skipped, nothing crossed)
    start = 0
    for m in lanes:
        line = scenario.polyline(m)[:, :2].astype(np.float64)
        n = math.ceil((len(line) - 1) / stride)
        total = sparse.lane_vectors[start:start + n].double().sum(0).numpy()
        assert np.allclose(total, line[-1] - line[0], atol=1e-3)
        assert np.allclose(sparse.lane_positions[start].numpy(), line[0], atol=1e-4)
        start += n
    assert start == len(sparse.lane_vectors)
