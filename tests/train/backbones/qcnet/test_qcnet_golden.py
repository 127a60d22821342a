"""This project's QCNet against the official QCNet modules' outputs on two scenes (../shared/golden/qcnet_official.pt,
README there), with the real switch `parity=official` (no monkeypatching):

- the model: the official weights (int8 codes × 2^exponent) mapped by qcnet/official.py (the importer's mapping)
  onto `build("qcnet", parity="official")`, the official inputs given as a QCNetBatch, run in float64 (the
  official raw-angle features at ±π differ between float32 and float64 by up to 1.4, README), and every stored
  output compared: polygon embeddings, agent embeddings at the current step (where the agent is valid there),
  proposed and refined locations and scales, mode logits and the three loss terms; each scene alone, and the
  two maps as one batch.
- the data: featurize (parity=official) of the same scenes against the official extractor's stores, field by
  field; a field that cannot be compared says why (a skipped test naming it).

A bug that keeps the parameter count and the SE(2) invariance (a heading difference with the wrong sign, temporal
edges one step short, the refinement fed another mode's proposal, a wrong weight mapping) changes these outputs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from qcnet_golden import HISTORY, load_golden, observed_steps, official_weights, sample_of
from smartpretrain.convert.argoverse2.read import read_scenario
from smartpretrain.convert.argoverse2.write import scenario_seed, simulate_scene, write_scenario
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones import build
from smartpretrain.train.backbones.qcnet import QCNet
from smartpretrain.train.backbones.qcnet.features import QCNetBatch, QCNetSample, collate
from smartpretrain.train.backbones.qcnet.model import QCNetPrediction
from smartpretrain.train.backbones.qcnet.official import OFFICIAL_CHECKPOINT

# float64 here vs the official float64 outputs stored as float32: the float32 rounding of values up to ~100 m.
RTOL, ATOL = 1e-6, 1e-6


@pytest.fixture(scope="module")
def golden() -> dict:
    return load_golden()


@pytest.fixture(scope="module")
def model(golden: dict) -> QCNet:
    config = golden["config"]
    assert (config["hidden_dim"], config["num_historical_steps"], config["num_future_steps"], config["num_modes"],
            config["input_dim"], config["output_head"]) == (128, HISTORY, 60, 6, 2, False)
    net = build("qcnet", parity="official")
    assert net.supervised_parameter_count() == golden["parameters"] == 7_660_673
    mapped = OFFICIAL_CHECKPOINT.to_project(official_weights(golden))
    own = net.state_dict()
    assert sorted(mapped) == sorted(own), "the name mapping does not cover both models"
    for name, value in mapped.items():
        assert value.shape == own[name].shape, name
    net.load_state_dict(mapped, strict=True)
    return net.double().eval()


def run(model: QCNet, batch: QCNetBatch) -> dict[str, torch.Tensor]:
    """Every stored output of one forward (the encoder once: it is most of the cost)."""
    with torch.no_grad():
        x_a, x_pl = model._scene(batch)
        out = model.decoder(model._graph(batch), x_a, x_pl)
        prediction = QCNetPrediction(trajectories=out.loc_refine, logits=out.logits, scale=out.scale_refine,
                                     proposal=out.loc_propose, proposal_scale=out.scale_propose)
        terms = model.loss_terms(batch, prediction)
    return {"x_pl": x_pl, "x_a": x_a[:, -1], "loc_propose_pos": out.loc_propose,
            "scale_propose_pos": out.scale_propose, "loc_refine_pos": out.loc_refine,
            "scale_refine_pos": out.scale_refine, "pi": out.logits, "loss_propose": terms["propose"],
            "loss_refine": terms["refine"], "loss_cls": terms["cls"], "loss": terms["loss"]}


def assert_matches(ours: dict[str, torch.Tensor], case: dict) -> None:
    expected, valid_now = case["outputs"], case["inputs"]["agent"]["valid_mask"][:, HISTORY - 1]
    for name, theirs in expected.items():
        mine = ours[name].float()
        if name == "x_a":  # the official state of an agent not valid at the current step is not defined
            mine, theirs = mine[valid_now], theirs[valid_now]
        assert mine.shape == theirs.shape, name
        torch.testing.assert_close(mine, theirs, rtol=RTOL, atol=ATOL, msg=lambda m, n=name: f"{n}: {m}")


@pytest.mark.parametrize("case", [0, 1])
def test_qcnet_matches_the_official_modules(golden: dict, model: QCNet, case: int) -> None:
    expected = golden["cases"][case]
    batch = collate([sample_of(expected["inputs"], f"golden-{case}")])
    assert_matches(run(model, batch), expected)


def test_the_two_maps_as_one_batch(golden: dict, model: QCNet) -> None:
    """Both scenes in one batch: point and polygon indices offset per scene, radius edges never across scenes.
    The map encoder only (the agent level's batching is the project's own tests'; a whole forward of both scenes
    in float64 would cost as much as both cases above)."""
    cases = golden["cases"]
    batch = collate([sample_of(c["inputs"], f"golden-{i}") for i, c in enumerate(cases)])
    with torch.no_grad():
        x_pl = model.map_encoder(batch).float()
    expected = torch.cat([c["outputs"]["x_pl"] for c in cases])
    torch.testing.assert_close(x_pl, expected, rtol=RTOL, atol=ATOL)


# --- data parity: featurize(parity=official) against the official extractor's stores ----------------------------

def golden_scenario(golden: dict, case: int, folder: Path) -> Scenario:
    """The scene the official stores were made from. The file holds no scenario rows, so it is rebuilt: the AV2
    generator (seed and scene numbers from the file) and the converter give the schema arrays; the golden tool then
    removed observations (10% holes, late starts, two futures), which only the stores record (`observed_steps`);
    that mask is applied to the schema's `valid`."""
    path = write_scenario(simulate_scene(scenario_seed(int(golden["seed"]), int(golden["scenes"][case]))), folder,
                          split="train")
    scenario = read_scenario(path, "train", ConvertConfig("argoverse2", track_filter="all"))[0]
    agent = golden["cases"][case]["inputs"]["agent"]
    observed = observed_steps(agent).numpy()
    kept = np.flatnonzero(scenario.valid[:, :HISTORY].any(axis=1))  # the official agent set, in row order
    assert len(kept) == int(agent["num_nodes"])
    np.testing.assert_array_equal(scenario.position[kept][observed][:, :2], agent["position"][..., :2][observed])
    valid = scenario.valid.copy()
    valid[kept] &= observed
    valid[np.setdiff1d(np.arange(scenario.num_agents), kept)] = False  # unseen in the history: not in the stores
    return scenario.replace(valid=valid, heading_valid=scenario.heading_valid & valid,
                            velocity_valid=scenario.velocity_valid & valid)


@pytest.fixture(scope="module")
def featurized(golden: dict, tmp_path_factory: pytest.TempPathFactory) -> list[QCNetSample]:
    folder = tmp_path_factory.mktemp("qcnet-golden")
    net = build("qcnet", parity="official")
    return [net.featurize(golden_scenario(golden, case, folder)) for case in range(len(golden["cases"]))]


def _angles_close(ours: torch.Tensor, theirs: torch.Tensor) -> None:
    torch.testing.assert_close(torch.remainder(ours - theirs + math.pi, 2 * math.pi) - math.pi,
                               torch.zeros_like(theirs), rtol=0, atol=1e-5)


def _agent(sample: QCNetSample, agent: dict) -> None:
    h = HISTORY
    observed = observed_steps(agent)[:, :h]
    assert sample.track_id and len(sample.track_id) == int(agent["num_nodes"])
    assert torch.equal(sample.valid, observed)
    assert torch.equal(sample.step_valid, agent["valid_mask"][:, :h])
    assert torch.equal(sample.agent_type, agent["type"].long())
    torch.testing.assert_close(sample.positions, agent["position"][:, :h, :2], rtol=0, atol=0)
    torch.testing.assert_close(sample.headings, agent["heading"][:, :h], rtol=0, atol=0)
    torch.testing.assert_close(sample.velocities, agent["velocity"][:, :h, :2], rtol=0, atol=0)
    now = observed[:, h - 1]
    torch.testing.assert_close(sample.origin[now], agent["position"][now, h - 1, :2], rtol=0, atol=0)
    torch.testing.assert_close(sample.heading[now], agent["heading"][now, h - 1], rtol=0, atol=0)


def _labels(sample: QCNetSample, agent: dict) -> None:
    assert torch.equal(sample.y_valid, agent["predict_mask"][:, HISTORY:])
    assert bool(sample.y_valid.any())
    torch.testing.assert_close(sample.y[sample.y_valid], agent["target"][..., :2][sample.y_valid], rtol=0,
                               atol=1e-5)


def _polygons(sample: QCNetSample, polygon: dict) -> None:
    torch.testing.assert_close(sample.pl_position, polygon["position"][:, :2], rtol=0, atol=1e-5)
    _angles_close(sample.pl_orientation, polygon["orientation"])
    assert torch.equal(sample.pl_type, polygon["type"].long())
    assert torch.equal(sample.pl_intersection, polygon["is_intersection"].long())


def _points(sample: QCNetSample, point: dict) -> None:
    torch.testing.assert_close(sample.pt_position, point["position"][:, :2], rtol=0, atol=1e-5)
    _angles_close(sample.pt_orientation, point["orientation"])
    torch.testing.assert_close(sample.pt_magnitude, point["magnitude"], rtol=0, atol=1e-5)
    assert torch.equal(sample.pt_type, point["type"].long())
    assert torch.equal(sample.pt_side, point["side"].long())


def _point_polygon(sample: QCNetSample, edges: dict) -> None:
    assert torch.equal(sample.pt_polygon, edges["edge_index"][1])
    assert torch.equal(edges["edge_index"][0], torch.arange(sample.pt_polygon.numel()))


def _polygon_edges(sample: QCNetSample, edges: dict) -> None:
    ours = sorted(zip(*sample.pl_edge_index.tolist(), sample.pl_edge_type.tolist()))
    theirs = sorted(zip(*edges["edge_index"].tolist(), edges["type"].tolist()))
    assert ours == theirs and theirs


COMPARED = {("agent", "position|heading|velocity|valid_mask[:50]|type"): ("agent", _agent),
            ("agent", "predict_mask[50:]|target[..., :2]"): ("agent", _labels),
            ("map_polygon", "position|orientation|type|is_intersection"): ("map_polygon", _polygons),
            ("map_point", "position|orientation|magnitude|type|side"): ("map_point", _points),
            ("map_point_to_map_polygon", "edge_index"): ("map_point_to_map_polygon", _point_polygon),
            ("map_polygon_to_map_polygon", "edge_index|type"): ("map_polygon_to_map_polygon", _polygon_edges)}
NOT_COMPARED = {
    "agent.valid_mask[50:] and which steps are observed": "the file stores no scenario rows: which steps the golden "
    "tool left observed (its holes, late starts and removed futures) is read from the stores themselves "
    "(golden_scenario), so the observation pattern is an input here, not a check (future observations reach the "
    "model only as predict_mask, compared as the labels' mask)",
    "agent.position[..., 2] / velocity[..., 2] / map_polygon.height / map_point.height": "heights: the official AV2 "
    "configuration has input_dim 2 and reads none; featurize makes 2-D inputs only",
    "agent.origin/heading of agents not observed at step 49": "the official frame there is position (0, 0) and "
    "heading 0 (step 49's zeros); the project frames such an agent at its last observed step (it gets no query "
    "and no label under either rule)",
    "agent.target[..., 2:]": "height and heading targets: QCNet's 2-D outputs (output_head False) train neither",
    "agent.category / agent.av_index": "not model inputs (the official model reads neither)",
}


@pytest.mark.parametrize("case", [0, 1])
@pytest.mark.parametrize("group", list(COMPARED), ids=lambda g: f"{g[0]}:{g[1]}")
def test_featurize_gives_the_official_inputs(golden: dict, featurized: list[QCNetSample], case: int,
                                             group: tuple[str, str]) -> None:
    store, check = COMPARED[group]
    check(featurized[case], golden["cases"][case]["inputs"][store])


@pytest.mark.parametrize("field", list(NOT_COMPARED))
def test_fields_the_schema_cannot_reproduce(golden: dict, field: str) -> None:
    pytest.skip(f"{field} not compared: {NOT_COMPARED[field]}")


def test_every_stored_field_is_accounted_for(golden: dict) -> None:
    """No stored input field is left out silently: each is compared above or named in NOT_COMPARED."""
    named = " ".join(f"{store} {fields}" for store, fields in COMPARED) + " " + " ".join(NOT_COMPARED)
    for store, fields in golden["cases"][0]["inputs"].items():
        for field in fields:
            if field != "num_nodes":
                assert field in named and store in named, f"{store}.{field}"
