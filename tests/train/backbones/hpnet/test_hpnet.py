"""HPNet backbone: the official parameter count, a forward/backward on every dataset's samples and windows,
predictions at each history step that read nothing after it, the loss against a loop written from the official
training step, the lane graph against path enumeration, and K = 1 mode tokens tiled to 6 (the contract every
family keeps — no leak, SE(2) invariance, pure encode, learning, the CLI — is ../test_backbone_contract.py).

Scenarios come from the sample generators of all three datasets, converted by the project's readers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from smartpretrain.convert.argoverse1.city_map import map_fingerprint
from smartpretrain.convert.argoverse1.read import read_scenario as read_av1
from smartpretrain.convert.argoverse1.write import write_sample as write_av1
from smartpretrain.convert.argoverse2.read import read_scenario as read_av2
from smartpretrain.convert.argoverse2.write import write_sample as write_av2
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.waymo.discover import discover as discover_womd
from smartpretrain.convert.waymo.read import read_scenario as read_womd
from smartpretrain.convert.waymo.write import write_sample as write_womd
from smartpretrain.schema import EdgeType, PolylineType, Scenario
from smartpretrain.train.backbones import Backbone, build
from smartpretrain.train.backbones.hpnet import HPNet
from smartpretrain.train.backbones.hpnet.lanes import lane_graph
from smartpretrain.train.backbones.registry import pretrain_options
from smartpretrain.train.data.views import window

# The official Argoverse 1 configuration (D 128, 8 heads, 2 attention rounds, 4 hops, H 20, F 30, K 6), counted
# from the official modules' shapes (modules/backbone.py + modules/map_encoder.py + layers/).
OFFICIAL_HPNET = 4_069_881


def history_of(dataset: str) -> tuple[int, int]:
    """(history steps, future steps) of a downstream sample of each dataset."""
    return {"argoverse2": (50, 60), "argoverse1": (20, 30), "waymo": (11, 80)}[dataset]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Scenario]:
    root = tmp_path_factory.mktemp("hpnet")
    out = {"argoverse2": read_av2(write_av2(root / "av2" / "train", 1, 11, progress=False)[0], "train",
                                  ConvertConfig("argoverse2", track_filter="all"))[0]}
    av1 = write_av1(root / "av1", 1, 5, progress=False)
    config = ConvertConfig("argoverse1", track_filter="all", map_dir=str(root / "av1" / "maps"))
    config = dataclasses.replace(config, map_fingerprint=map_fingerprint(root / "av1" / "maps"))
    out["argoverse1"] = read_av1(av1[0], "train", config)[0]
    write_womd(root / "womd" / "training", 1, 5, progress=False)
    item = discover_womd(root / "womd" / "training")["training"][0]
    out["waymo"] = read_womd(item, "training", ConvertConfig("waymo", track_filter="all"))[0]
    return out


def near(scenario: Scenario, keep_m: float, max_agents: int = 12) -> Scenario:
    """The agents observed at the current step within `keep_m` of the first such agent (a small, fast scene)."""
    now = scenario.position[:, scenario.current_step, :2].astype(np.float64)
    seen = np.flatnonzero(scenario.valid[:, scenario.current_step])
    focal = np.flatnonzero(scenario.is_focal)
    centre = now[int(focal[0]) if focal.size else int(seen[0])]
    rows = seen[np.linalg.norm(now[seen] - centre, axis=1) < keep_m][:max_agents]
    fields = ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty",
              "position", "heading", "velocity", "size", "valid", "heading_valid", "velocity_valid")
    return scenario.replace(track_id=[scenario.track_id[i] for i in rows],
                            **{name: getattr(scenario, name)[rows] for name in fields})


def small(history: int = 20, future: int = 30, **options: object) -> HPNet:
    torch.manual_seed(0)
    return build("hpnet32", history_steps=history, future_steps=future, **options)


# --- model size ------------------------------------------------------------------------------------------------

def test_parameter_count_matches_the_official_configuration() -> None:
    net = build("hpnet")
    count = sum(p.numel() for p in net.parameters())
    print(f"hpnet: {count:,} parameters (official {OFFICIAL_HPNET:,})")
    assert abs(count - OFFICIAL_HPNET) <= 0.01 * OFFICIAL_HPNET
    assert isinstance(net, Backbone) and net.num_modes == 6 and (net.history_steps, net.future_steps) == (20, 30)
    keys = set(net.encoder_state_dict())
    assert "mode_tokens.weight" in keys and any(k.startswith("proposal_attention.") for k in keys)
    assert not any(k.startswith(("proposal_head.", "refine_", "anchor_embed.", "prob_head.")) for k in keys)
    # pre-training builds one mode token: the only parameters that depend on K
    one = build("hpnet", **pretrain_options("hpnet"))
    assert one.num_modes == 1 and sum(p.numel() for p in one.parameters()) == count - 5 * 128
    av2 = build("hpnet-av2")
    assert (av2.history_steps, av2.future_steps) == (50, 60)
    # F enters the proposal, anchor and refinement MLPs only: 3 x 128 x 2 x 30 more weights, 2 x 2 x 30 biases
    assert sum(p.numel() for p in av2.parameters()) == count + 3 * 128 * 60 + 2 * 60


# --- every dataset ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dataset", ["argoverse2", "argoverse1", "waymo"])
def test_forward_backward_on_downstream_samples_and_windows(datasets: dict[str, Scenario], dataset: str) -> None:
    scenario = near(datasets[dataset], 30.0)
    history, future = history_of(dataset)
    assert scenario.current_step == history - 1
    net = small(history, future).train()
    sample = net.featurize(scenario)
    assert sample.positions.shape[1:] == (history, 2) and sample.y.shape[1:] == (future, 2)
    assert sample.lane_position.shape[0] > 0 and sample.lane_edge_index.shape[1] > 0
    batch = net.collate([sample, net.featurize(window(datasets[dataset], 0, history))])
    assert batch.num_scenes == 2 and bool(net.has_labels(batch).any())
    prediction = net(batch)
    assert prediction.trajectories.shape == (batch.num_agents, 6, future, 2)
    assert prediction.refined.shape == (batch.num_agents, history, 6, future, 2)
    loss = net.loss(batch, prediction)
    assert torch.isfinite(loss) and loss.item() > 0
    loss.backward()
    for name in ("map_encoder.lane_attn.q.weight", "mode_tokens.weight", "proposal_attention.history_layers.0.q.weight",
                 "refine_head.0.weight", "prob_head.3.weight"):
        grad = net.get_parameter(name).grad
        assert grad is not None and grad.abs().sum() > 0, name


# --- causality -------------------------------------------------------------------------------------------------

def test_the_prediction_made_at_a_step_reads_no_later_step(datasets: dict[str, Scenario]) -> None:
    """Moving every agent at the steps after s changes nothing predicted at steps <= s (historical prediction
    attention only looks back), and moving them at steps before s changes what is predicted at s."""
    net = small(50, 60, map_radius=1e6).eval()  # the whole map: the crop itself follows all history steps
    scene = near(datasets["argoverse2"], 30.0)
    s = 30  # a history step (the current one is 49)

    def moved(steps: slice) -> Scenario:
        position = scene.position.astype(np.float64)
        rng = np.random.default_rng(0)
        position[:, steps, :2] += rng.normal(0.0, 1.5, position[:, steps, :2].shape)
        position[~scene.valid] = 0.0
        return scene.replace(position=position)

    with torch.no_grad():
        base = net(net.collate([net.featurize(scene)]))
        later = net(net.collate([net.featurize(moved(slice(s + 1, scene.current_step + 1)))]))
        earlier = net(net.collate([net.featurize(moved(slice(0, s)))]))
    for name in ("proposal", "refined", "step_logits"):
        a, b = getattr(base, name), getattr(later, name)
        assert torch.allclose(a[:, : s + 1], b[:, : s + 1], atol=1e-5), name
        assert not torch.allclose(a[:, s + 1:], b[:, s + 1:], atol=1e-3), name
        assert not torch.allclose(a[:, s], getattr(earlier, name)[:, s], atol=1e-3), name


# --- the loss --------------------------------------------------------------------------------------------------

def huber(d: float) -> float:
    return 0.5 * d * d if abs(d) < 1.0 else abs(d) - 0.5


def test_loss_matches_a_loop_over_agents_and_steps(datasets: dict[str, Scenario]) -> None:
    """The official training step written as loops over (agent, history step), from the scenario's own arrays:
    best mode by the proposal's summed L2 error over observed target steps; SmoothL1 summed over x, y of the best
    proposal and of the best refinement, averaged over observed target steps; NLL of the best mode."""
    net = small(50, 60).eval()
    scene = near(datasets["argoverse2"], 30.0, 8)
    # make some agents vanish for a while so that the predict mask and target masks matter
    valid = scene.valid.copy()
    valid[1, 20:24] = False
    valid[2, 45:55] = False
    valid[3, :40] = False
    position = np.where(valid[..., None], scene.position, 0.0)
    scene = scene.replace(valid=valid, position=position)
    batch = net.collate([net.featurize(scene)])
    with torch.no_grad():
        prediction = net(batch)
        loss = net.loss(batch, prediction).item()
    history, future = 50, 60
    current = scene.current_step
    reg_p, reg_r, nll = [], [], []
    for i, track in enumerate(batch.track_id):
        r = scene.track_id.index(track)
        for s in range(history):
            t = current - history + 1 + s
            if not (t >= 1 and scene.valid[r, t] and scene.valid[r, t - 1]):
                continue
            steps = [t + 1 + j for j in range(future)]
            seen = [u < scene.valid.shape[1] and bool(scene.valid[r, u]) for u in steps]
            if not any(seen):
                continue
            proposal = prediction.proposal[i, s].double().numpy()
            refined = prediction.refined[i, s].double().numpy()
            target = np.array([scene.position[r, u, :2] if ok else (0.0, 0.0) for u, ok in zip(steps, seen)],
                              dtype=np.float64)
            error = [sum(np.linalg.norm(proposal[k, j] - target[j]) for j in range(future) if seen[j])
                     for k in range(6)]
            best = int(np.argmin(error))
            for j in range(future):
                if seen[j]:
                    reg_p.append(sum(huber(d) for d in proposal[best, j] - target[j]))
                    reg_r.append(sum(huber(d) for d in refined[best, j] - target[j]))
            logits = prediction.step_logits[i, s].double().numpy()
            nll.append(-(logits[best] - np.log(np.exp(logits).sum())))
    assert len(nll) > 100 and len(reg_p) > 1000
    expected = np.mean(reg_p) + np.mean(reg_r) + np.mean(nll)
    assert loss == pytest.approx(expected, rel=1e-4)


# --- map -------------------------------------------------------------------------------------------------------

def paths_of_length(edges: set[tuple[int, int]], k: int) -> set[tuple[int, int]]:
    reach = set(edges)
    for _ in range(k - 1):
        reach = {(a, c) for a, b in reach for b2, c in edges if b == b2}
    return reach


def test_lane_graph_follows_the_official_directions_and_hops(datasets: dict[str, Scenario]) -> None:
    scenario = datasets["argoverse2"]
    lanes = np.flatnonzero(scenario.polyline_type == PolylineType.LANE_CENTERLINE)
    index, hop, kind = lane_graph(scenario, lanes, 3)
    row = {int(p): i for i, p in enumerate(lanes)}
    # schema edge (a, b, R): "b is the R of a"; the official edge runs from b (predecessor / successor /
    # neighbour) to the lane a
    relation: dict[int, set[tuple[int, int]]] = {0: set(), 1: set(), 2: set()}
    for (a, b), t in zip(scenario.edge_index.tolist(), scenario.edge_type.tolist()):
        if a in row and b in row:
            if t in (EdgeType.LEFT_NEIGHBOR, EdgeType.RIGHT_NEIGHBOR):
                relation[0].add((row[b], row[a]))
            elif t == EdgeType.PREDECESSOR:
                relation[1].add((row[b], row[a]))
            elif t == EdgeType.SUCCESSOR:
                relation[2].add((row[b], row[a]))
    assert all(relation[k] for k in (1, 2)), "the generated map should have predecessors and successors"
    got = {(int(t), int(h)): set() for t, h in zip(kind, hop)}
    for (a, b), t, h in zip(index.T.tolist(), kind.tolist(), hop.tolist()):
        got[(t, int(h))].add((a, b))
    assert got.get((0, 1), set()) == relation[0]
    for t in (1, 2):
        for k in (1, 2, 3):
            assert got.get((t, k), set()) == paths_of_length(relation[t], k), (t, k)
    assert not any(h != 1 for t, h in zip(kind.tolist(), hop.tolist()) if t == 0)


# --- K = 1 pre-training, K = 6 fine-tuning ---------------------------------------------------------------------

def test_one_pretrained_mode_token_is_tiled_to_six(datasets: dict[str, Scenario]) -> None:
    one = small(50, 60, num_modes=1).eval()
    with torch.no_grad():
        one.mode_tokens.weight.normal_()  # a token that is not the initialisation
    six = small(50, 60).eval()
    missing, unexpected = six.load_encoder_state_dict(one.encoder_state_dict())
    assert unexpected == [] and "mode_tokens.weight" not in missing
    assert missing and all(k.startswith(("proposal_head.", "anchor_embed.", "refine_", "prob_head.",
                                         "mode_relation_embed.")) for k in missing)
    tokens = six.mode_tokens.weight
    assert tokens.shape == (6, 32)
    for k in range(6):
        assert torch.equal(tokens[k], one.mode_tokens.weight[0])
    for name, value in one.encoder_state_dict().items():
        if name != "mode_tokens.weight":
            assert torch.equal(six.state_dict()[name], value), name
    # six identical tokens: every mode of the fine-tuning model starts as the same prediction
    batch = one.collate([one.featurize(near(datasets["argoverse2"], 30.0))])
    with torch.no_grad():
        proposal = six(batch).proposal
    for k in range(1, 6):
        torch.testing.assert_close(proposal[:, :, k], proposal[:, :, 0], atol=1e-5, rtol=1e-5)
    # training sets the modes apart (dropout differs per token; only the best mode is regressed)
    six.train()
    train_batch = six.collate([six.featurize(near(datasets["argoverse2"], 20.0, 4))])
    optimizer = torch.optim.AdamW(six.parameters(), lr=1e-3)
    for _ in range(2):
        loss = six.loss(train_batch, six(train_batch))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    tokens = six.mode_tokens.weight.detach()
    assert all(not torch.allclose(tokens[a], tokens[b]) for a in range(6) for b in range(a))
    with pytest.raises(ValueError, match=r"mode_tokens\.weight: file \(6, 32\) vs model \(1, 32\)"):
        small(50, 60, num_modes=1).load_encoder_state_dict(six.encoder_state_dict())


def test_an_empty_map_and_a_lone_agent_still_run(datasets: dict[str, Scenario]) -> None:
    scene = near(datasets["argoverse2"], 1.0, 1)
    bare = scene.replace(map_points=scene.map_points[:0], polyline_offsets=np.zeros(1, dtype=np.int32),
                         **{name: getattr(scene, name)[:0] for name in (
                             "polyline_type", "polyline_source_id", "lane_type", "mark_type", "road_edge_type",
                             "is_intersection", "turn_direction", "has_traffic_control", "speed_limit_mps")},
                         edge_index=scene.edge_index[:0], edge_type=scene.edge_type[:0],
                         external_edge_src=scene.external_edge_src[:0],
                         external_edge_type=scene.external_edge_type[:0],
                         external_edge_target_id=scene.external_edge_target_id[:0],
                         signal_lane=scene.signal_lane[:0], signal_stop_point=scene.signal_stop_point[:0],
                         signal_state=scene.signal_state[:, :0])
    net = small(50, 60).train()
    batch = net.collate([net.featurize(bare)])
    assert batch.num_agents == 1 and batch.lane_position.shape[0] == 0
    loss = net.loss(batch, net(batch))
    assert torch.isfinite(loss)
    loss.backward()
