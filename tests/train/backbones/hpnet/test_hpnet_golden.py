"""This project's HPNet with `parity=official` against the official HPNet's outputs on three AV1 scenes
(../shared/golden/hpnet_official.pt, README there): the official-named weights through the import mapping
(hpnet/official.py, what `sp-train import-checkpoint --format hpnet` uses), the official inputs given as an
HPNetBatch, and every stored output compared bitwise — lane embeddings, the tokens the two trajectory heads read,
every history step's proposals and refinements, mode probabilities, the loss and its terms, the trained rows and
their labels, and the size of every attention graph — per scene and for the three scenes as one batch.

Data parity: the golden scenes are the project's own AV1 sample (seed 7) read by the converter, cut and thinned by
the generator; the stored inputs name which tracks and steps it kept, so the test rebuilds each scene from the
regenerated sample and checks that `featurize` with parity=official gives the official inputs (agent order, step
heading, motion length, lane crop, lane and segment features, lane graph).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones import build
from smartpretrain.train.backbones.hpnet import HPNet
from smartpretrain.train.backbones.hpnet.features import HPNetBatch, HPNetSample
from smartpretrain.train.backbones.hpnet.loss import loss_terms, step_targets
from smartpretrain.train.backbones.hpnet.official import OFFICIAL_CHECKPOINT, to_project
from smartpretrain.train.frames import to_agent_frame

GOLDEN = Path(__file__).resolve().parents[4] / ".." / "shared" / "golden" / "hpnet_official.pt"
OFFICIAL_PARAMETERS = 4_069_881
CASES = (0, 1, 2)
# Attention graphs by the official edge names -> (our module, by attribute path)
GRAPHS = {
    "c2l": "map_encoder.segment_attn", "l2l": "map_encoder.lane_attn",
    "t2m": "proposal_context.track_attn", "l2m": "proposal_context.lane_attn",
    "m2m_a": "proposal_attention.agent_layers.0", "m2m_h": "proposal_attention.history_layers.0",
    "m2m_s": "proposal_attention.mode_layers.0",
    "t2n": "refine_context.track_attn", "l2n": "refine_context.lane_attn",
    "n2n_a": "refine_attention.agent_layers.0", "n2n_h": "refine_attention.history_layers.0",
    "n2n_s": "refine_attention.mode_layers.0",
}


@pytest.fixture(scope="module")
def golden() -> dict:
    if not GOLDEN.is_file():
        pytest.skip(f"official HPNet golden outputs not found at {GOLDEN.resolve()} (kept outside the repository, "
                    f"in ../shared/golden)")
    return torch.load(GOLDEN, map_location="cpu", weights_only=True)


def official_weights(golden: dict) -> dict[str, torch.Tensor]:
    """The weights the official model ran with: int8 codes times their scale, under the official names."""
    return {name: q.float() * golden["state_dict_scale"][name] for name, q in golden["state_dict_int8"].items()}


def official_model(weights: dict[str, torch.Tensor]) -> HPNet:
    net = build(OFFICIAL_CHECKPOINT.preset, **OFFICIAL_CHECKPOINT.model_options)
    net.load_state_dict(to_project(weights), strict=True)
    return net.eval()


@pytest.fixture(scope="module")
def model(golden: dict) -> HPNet:
    config = golden["config"]
    net = official_model(official_weights(golden))
    assert (net.embed_dim, net.history_steps, net.future_steps, net.num_modes) == (
        config["hidden_dim"], config["num_historical_steps"], config["num_future_steps"], config["num_modes"])
    assert (net.pos_duration, net.pred_duration, net.a2a_radius, net.l2a_radius, net.num_hops) == (
        config["pos_duration"], config["pred_duration"], config["a2a_radius"], config["l2a_radius"],
        config["num_hops"])
    assert sum(p.numel() for p in net.parameters()) == config["num_parameters"]
    return net


def sample_of(case: dict, history: int) -> HPNetSample:
    """The official HeteroData fields of one scene as our sample (lane edges: the official k-hop graph)."""
    agent, lane, outputs = case["inputs"]["agent"], case["inputs"]["lane"], case["outputs"]
    assert bool(lane["visible_mask"].all()), "LaneRandomOcclusion(0.0): every lane visible"
    n = int(agent["num_nodes"])
    positions, visible = agent["position"], agent["visible_mask"]
    valid = visible[:, :history]
    steps = torch.arange(history).expand(n, -1)
    last = torch.where(valid, steps, -1).max(dim=1).values
    origin = positions[torch.arange(n), last]
    heading = agent["heading"][torch.arange(n), last]
    future, future_valid = positions[:, history:], visible[:, history:]
    y_valid = future_valid & valid[:, -1:]
    y = torch.from_numpy(to_agent_frame(future.numpy(), origin.numpy(), heading.numpy()))
    y[~y_valid] = 0.0
    attributes = torch.stack([lane["length"], lane["is_intersection"].float(), lane["turn_direction"].float(),
                              lane["traffic_control"].float()], dim=-1)
    centerline = case["inputs"]["centerline"]
    return HPNetSample(
        scenario_id=str(int(case["scenario_id"])), track_id=[str(i) for i in range(n)],
        positions=positions[:, :history], valid=valid, motion_length=agent["length"], step_heading=agent["heading"],
        origin=origin, heading=heading, current_valid=valid[:, -1], future=future, future_valid=future_valid,
        y=y, y_valid=y_valid, lane_position=lane["position"], lane_heading=lane["heading"],
        lane_attributes=attributes, segment_position=centerline["position"], segment_heading=centerline["heading"],
        segment_length=centerline["length"],
        segment_lane=case["inputs"]["centerline__lane"]["centerline_to_lane_edge_index"][1],
        lane_edge_index=outputs["l2l_edge_index"], lane_edge_hop=outputs["l2l_edge_hop"].float(),
        lane_edge_type=outputs["l2l_edge_type"])


def run(net: HPNet, batch: HPNetBatch) -> dict[str, torch.Tensor]:
    """Every output the golden file stores, from one forward (the heads' inputs and every attention graph's size
    per scene through forward pre-hooks: nothing of the model is replaced)."""
    seen: dict[str, torch.Tensor] = {}
    hooks = [net.proposal_head.register_forward_pre_hook(lambda _, args: seen.__setitem__("proposal", args[0])),
             net.refine_head.register_forward_pre_hook(lambda _, args: seen.__setitem__("refine", args[0]))]
    for name, path in GRAPHS.items():  # args: x_src, x_dst, src, dst, ...
        hooks.append(net.get_submodule(path).register_forward_pre_hook(
            lambda _, args, name=name: seen.__setitem__(name, args[3])))
    try:
        with torch.no_grad():
            lanes = net.map_encoder(batch)
            prediction = net(batch)
            loss = net.loss(batch, prediction)
    finally:
        for hook in hooks:
            hook.remove()
    n, steps, k = prediction.step_logits.shape
    scenes = batch.num_scenes
    graphs = {}
    for name in GRAPHS:  # destination → its scene: a lane (map graphs) or a prediction token (n·H + s)·K + k
        dst = seen[name]
        scene = batch.lane_batch[dst] if name in ("c2l", "l2l") else batch.agent_batch[dst // (steps * k)]
        graphs[name] = torch.bincount(scene, minlength=scenes)
    return {
        "lane_embs": lanes, "traj_propose": prediction.proposal, "traj_output": prediction.refined,
        "step_logits": prediction.step_logits, "prob_output": prediction.step_logits.softmax(dim=-1),
        "proposal_tokens": seen["proposal"].view(n, steps, k, -1)[:, -1],
        "refine_tokens": seen["refine"].view(n, steps, k, -1)[:, -1], "loss": loss, "graphs": graphs,
    }


def assert_outputs(ours: dict[str, torch.Tensor], expected: dict, agents: slice, lanes: slice) -> None:
    for name, rows in (("lane_embs", lanes), ("traj_propose", agents), ("traj_output", agents),
                       ("prob_output", agents), ("proposal_tokens", agents), ("refine_tokens", agents)):
        value = ours[name][rows]
        assert value.shape == expected[name].shape, name
        torch.testing.assert_close(value, expected[name], rtol=0, atol=0, msg=name)


def scene_rows(golden: dict) -> list[tuple[slice, slice]]:
    """(agent rows, lane rows) of each case in the batch of all three."""
    out, agent, lane = [], 0, 0
    for case in golden["cases"]:
        n, m = int(case["inputs"]["agent"]["num_nodes"]), int(case["inputs"]["lane"]["num_nodes"])
        out.append((slice(agent, agent + n), slice(lane, lane + m)))
        agent, lane = agent + n, lane + m
    return out


@pytest.fixture(scope="module")
def batched(golden: dict, model: HPNet) -> dict[str, torch.Tensor]:
    """One forward of the three scenes as one batch (the full model is the test's cost; everything reuses it)."""
    return run(model, model.collate([sample_of(c, model.history_steps) for c in golden["cases"]]))


# --- the switch ---------------------------------------------------------------------------------------------

def test_parity_official_has_the_official_parameter_count() -> None:
    net = build("hpnet", parity="official")
    assert sum(p.numel() for p in net.parameters()) == OFFICIAL_PARAMETERS
    assert sum(p.numel() for p in build("hpnet").parameters()) == OFFICIAL_PARAMETERS + 7 * 2 * 128  # cos/sin
    with pytest.raises(ValueError, match="hpnet: parity must be one of project, official"):
        build("hpnet", parity="paper")


def test_the_import_mapping_covers_every_tensor_of_both_models(golden: dict) -> None:
    weights = official_weights(golden)
    mapped = to_project(weights)
    own = build("hpnet", parity="official").state_dict()
    assert len(mapped) == len(weights) and sorted(mapped) == sorted(own)
    assert [name for name in mapped if mapped[name].shape != own[name].shape] == []
    assert OFFICIAL_CHECKPOINT.family == "hpnet" and OFFICIAL_CHECKPOINT.model_options == {"parity": "official"}
    with pytest.raises(ValueError, match="'net.blocks.0.weight' is not a tensor of the official HPNet"):
        to_project({"net.blocks.0.weight": torch.zeros(1)})


# --- the network ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES)
def test_every_output_equals_the_official_bitwise(golden: dict, model: HPNet, batched: dict, case: int) -> None:
    """Each scene's rows of the batched forward against the official run of that scene alone."""
    outputs = golden["cases"][case]["outputs"]
    agents, lanes = scene_rows(golden)[case]
    assert_outputs(batched, outputs, agents, lanes)
    for name in GRAPHS:
        assert int(batched["graphs"][name][case]) == int(outputs["edge_counts"][name]), name
    batch = model.collate([sample_of(golden["cases"][case], model.history_steps)])
    terms = loss_terms(batch, batched["traj_propose"][agents], batched["traj_output"][agents],
                       batched["step_logits"][agents], model.num_visible_steps, official_rows=True)
    # the rows the official loss trains and their labels
    assert torch.equal(terms.rows, outputs["predict_mask"])
    assert torch.equal(terms.best, outputs["best_mode"][outputs["predict_mask"]])
    _, target_mask = step_targets(batch)
    assert int((terms.rows & ~target_mask.any(dim=-1)).sum()) == int(outputs["rows_without_target"])
    for name, value in (("reg_loss_propose", terms.reg_proposal), ("reg_loss_refine", terms.reg_refined),
                        ("prob_loss", terms.classification), ("loss", terms.total)):
        # the official classification is nll(log(softmax)), ours cross_entropy(logits): equal up to rounding
        torch.testing.assert_close(value, outputs[name], rtol=0, atol=2e-6, msg=name)


def test_the_batch_loss_and_graphs_equal_the_official(golden: dict, batched: dict) -> None:
    for name in GRAPHS:
        assert batched["graphs"][name].tolist() == [int(c["outputs"]["edge_counts"][name]) for c in golden["cases"]]
    torch.testing.assert_close(batched["loss"], golden["batch_loss"]["loss"], rtol=0, atol=2e-6)


def test_project_loss_relates_to_the_official_one_as_documented(golden: dict, model: HPNet, batched: dict) -> None:
    """parity=project's loss leaves out rows without an observed target; adding their NLL gives the official."""
    case = 1  # a scene with rows without a target
    outputs = golden["cases"][case]["outputs"]
    assert int(outputs["rows_without_target"]) > 0
    agents, _ = scene_rows(golden)[case]
    batch = model.collate([sample_of(golden["cases"][case], model.history_steps)])
    ours = loss_terms(batch, batched["traj_propose"][agents], batched["traj_output"][agents],
                      batched["step_logits"][agents], model.num_visible_steps, official_rows=False)
    mask = outputs["predict_mask"]
    nll = -torch.log(outputs["prob_output"][mask]).gather(1, outputs["best_mode"][mask][:, None]).mean()
    torch.testing.assert_close(ours.total - ours.classification + nll, outputs["loss"], rtol=0, atol=2e-6)
    assert not torch.equal(ours.rows, mask)


def test_a_wrong_weight_mapping_changes_the_outputs(golden: dict) -> None:
    """The comparison sees the mapping: two same-shape official tensors swapped (the segment→lane and lane→lane
    attentions' query weights) move the lane embeddings far beyond the exactness the right mapping reaches."""
    weights = official_weights(golden)
    a, b = "MapEncoder.c2l_attn_layer.q.weight", "MapEncoder.l2l_attn_layer.q.weight"
    swapped = {**weights, a: weights[b], b: weights[a]}
    net = official_model(swapped)
    expected = golden["cases"][0]
    with torch.no_grad():
        lanes = net.map_encoder(net.collate([sample_of(expected, net.history_steps)]))
    assert float((lanes - expected["outputs"]["lane_embs"]).abs().max()) > 1e-2


# --- data parity ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def scenes(golden: dict, tmp_path_factory: pytest.TempPathFactory) -> list[tuple[Scenario, np.ndarray]]:
    """Each golden scene rebuilt from the regenerated sample: the tracks the generator kept (matched by their
    positions; schema row order) with the steps it kept (the stored visible mask); the map as converted."""
    pytest.importorskip("polars", reason="the AV1 converter (the convert extra) rebuilds the golden scenes")
    from smartpretrain.convert.argoverse1.city_map import map_fingerprint
    from smartpretrain.convert.argoverse1.read import read_scenario
    from smartpretrain.convert.argoverse1.write import write_sample
    from smartpretrain.convert.config import ConvertConfig

    root = tmp_path_factory.mktemp("hpnet_golden")
    paths = write_sample(root, len(golden["cases"]), 7, progress=False)
    config = ConvertConfig("argoverse1", track_filter="all", map_dir=str(root / "maps"))
    config = dataclasses.replace(config, map_fingerprint=map_fingerprint(root / "maps"))
    out = []
    for path, case in zip(paths, golden["cases"]):
        scenario = read_scenario(path, "train", config)[0]
        assert path.stem == str(int(case["scenario_id"])), "the sample writer no longer makes the golden scenes"
        agent = case["inputs"]["agent"]
        position, visible = agent["position"].numpy(), agent["visible_mask"].numpy()
        steps = visible.shape[1]
        rows = []
        for xy, seen in zip(position, visible):
            error = np.abs(scenario.position[:, :steps, :2] - xy).max(axis=-1)
            match = np.flatnonzero(np.where(seen, error, 0.0).max(axis=1) == 0.0)
            assert match.size == 1, "each official track is one track of the regenerated scene"
            rows.append(int(match[0]))
        order = np.argsort(rows)  # the rebuilt scene keeps the schema's row order
        kept = np.asarray(rows)[order]
        valid = np.zeros((kept.size, scenario.valid.shape[1]), dtype=bool)
        valid[:, :steps] = visible[order]
        fields = ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty", "position",
                  "heading", "velocity", "size", "heading_valid", "velocity_valid")
        rebuilt = scenario.replace(track_id=[scenario.track_id[i] for i in kept], valid=valid,
                                   **{name: getattr(scenario, name)[kept] for name in fields})
        out.append((rebuilt, order))
    return out


@pytest.fixture(scope="module")
def featurizer() -> HPNet:
    return build("hpnet", parity="official")


@pytest.mark.parametrize("case", CASES)
def test_featurize_with_parity_official_gives_the_official_inputs(golden: dict, scenes: list, featurizer: HPNet,
                                                                  case: int) -> None:
    scenario, order = scenes[case]
    inputs, outputs = golden["cases"][case]["inputs"], golden["cases"][case]["outputs"]
    agent, lane, centerline = inputs["agent"], inputs["lane"], inputs["centerline"]
    sample = featurizer.featurize(scenario)
    history = featurizer.history_steps
    # agent order: first appearance (the rebuilt scene is in schema row order, the official is not)
    expected_ids = [scenario.track_id[i] for i in np.argsort(order)]
    assert sample.track_id == expected_ids
    assert sample.track_id[int(agent["agent_index"])] == scenario.track_id[int(np.flatnonzero(scenario.is_focal)[0])]
    assert torch.equal(sample.valid, agent["visible_mask"][:, :history])
    assert torch.equal(sample.future_valid, agent["visible_mask"][:, history:])
    assert torch.equal(sample.positions, agent["position"][:, :history])
    assert torch.equal(sample.future, agent["position"][:, history:])
    for name, ours, theirs in (("length", sample.motion_length, agent["length"]),
                               ("heading", sample.step_heading, agent["heading"])):
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-6, msg=name)  # float64 vs float32 arithmetic
    # lanes: the official crop, in map order, with the official features
    assert sample.lane_position.shape[0] == int(lane["num_nodes"])
    torch.testing.assert_close(sample.lane_position, lane["position"], rtol=0, atol=0)
    torch.testing.assert_close(sample.lane_heading, lane["heading"], rtol=0, atol=1e-6)
    expected_attributes = torch.stack([lane["length"], lane["is_intersection"].float(),
                                       lane["turn_direction"].float(), lane["traffic_control"].float()], dim=-1)
    torch.testing.assert_close(sample.lane_attributes, expected_attributes, rtol=1e-6, atol=1e-5)
    assert torch.equal(sample.segment_lane, inputs["centerline__lane"]["centerline_to_lane_edge_index"][1])
    torch.testing.assert_close(sample.segment_position, centerline["position"], rtol=0, atol=1e-5)
    torch.testing.assert_close(sample.segment_heading, centerline["heading"], rtol=0, atol=1e-6)
    torch.testing.assert_close(sample.segment_length, centerline["length"], rtol=0, atol=1e-6)
    # the k-hop lane graph (the official orders its adjacent edges by lane, ours by (source, destination))
    ours = set(zip(*sample.lane_edge_index.tolist(), sample.lane_edge_hop.long().tolist(),
                   sample.lane_edge_type.tolist()))
    theirs = set(zip(*outputs["l2l_edge_index"].tolist(), outputs["l2l_edge_hop"].tolist(),
                     outputs["l2l_edge_type"].tolist()))
    assert ours == theirs and len(ours) == sample.lane_edge_index.shape[1]


def test_parity_project_featurize_differs_where_documented(scenes: list, featurizer: HPNet) -> None:
    """What the switch changes on these scenes: the project's radius crop is a subset of the official lanes, its
    agents stay in row order, and its step headings differ at the steps without their own motion."""
    differ_order, differ_heading = 0, 0
    nets = [featurizer, build("hpnet")]
    for scenario, _ in scenes:
        official, project = (net.featurize(scenario) for net in nets)
        official_lanes = {tuple(p) for p in official.lane_position.tolist()}
        assert {tuple(p) for p in project.lane_position.tolist()} <= official_lanes
        assert project.track_id == sorted(project.track_id, key=scenario.track_id.index)
        differ_order += project.track_id != official.track_id
        by_id = [project.track_id.index(t) for t in official.track_id]
        differ_heading += int((project.step_heading[by_id] != official.step_heading).sum())
    assert differ_order > 0 and differ_heading > 0
