"""QCNet backbone: the official parameter count, forward + backward on every dataset, the SSL decoder's embedding
(pure, SE(2)-invariant) and the SSL weights, and the loss against the official formula written out per agent and
step (the contract every family keeps — no leak, SE(2) invariance, pure encode, learning, the CLI — is
../test_backbone_contract.py).

Scenes come from the generators of all three native formats, converted by the project's readers; the model is the
CPU preset `qcnet32` unless a test says otherwise."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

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
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones import Backbone, build
from smartpretrain.train.backbones.qcnet.features import QCNetBatch
from smartpretrain.train.backbones.qcnet.loss import qcnet_loss
from smartpretrain.train.backbones.qcnet.model import QCNetPrediction
from smartpretrain.train.data.views import window

OFFICIAL_PARAMETERS = 7_660_673  # QCNet, AV2: 50/60 steps, hidden 128, 8 heads of 16, 6 modes


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Scenario]:
    root = tmp_path_factory.mktemp("qcnet")
    av2 = read_av2(write_av2(root / "av2" / "train", 1, 7, progress=False)[0], "train",
                   ConvertConfig("argoverse2", track_filter="all"))[0]
    av1_paths = write_av1(root / "av1", 1, 7, progress=False)
    config = ConvertConfig("argoverse1", track_filter="all", map_dir=str(root / "av1" / "maps"))
    config = dataclasses.replace(config, map_fingerprint=map_fingerprint(root / "av1" / "maps"))
    av1 = read_av1(av1_paths[0], "train", config)[0]
    write_womd(root / "womd" / "training", 1, 7, progress=False)
    item = discover_womd(root / "womd" / "training")["training"][0]
    womd = read_womd(item, "training", ConvertConfig("waymo", track_filter="all"))[0]
    return {"argoverse2": av2, "argoverse1": av1, "waymo": womd}


def small(scenario: Scenario, keep_m: float = 40.0) -> Scenario:
    """The agents observed at the current step within `keep_m` of the first scored/focal one (a fast scene)."""
    now = scenario.position[:, scenario.current_step, :2]
    centre = int(np.flatnonzero(scenario.valid[:, scenario.current_step])[0])
    rows = np.flatnonzero(scenario.valid[:, scenario.current_step]
                          & (np.linalg.norm(now - now[centre], axis=1) < keep_m))
    names = ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty", "position", "heading",
             "velocity", "size", "valid", "heading_valid", "velocity_valid")
    return scenario.replace(track_id=[scenario.track_id[i] for i in rows],
                            **{name: getattr(scenario, name)[rows] for name in names})


def future_of(scenario: Scenario) -> int:
    return scenario.num_native_steps - scenario.current_step - 1


def tensors_of(batch: QCNetBatch) -> dict[str, torch.Tensor]:
    return {name: value.clone() for name, value in batch.tensors().items()}


# --- size ------------------------------------------------------------------------------------------------------

def test_parameter_count_matches_official() -> None:
    net = build("qcnet", ssl_embedding="decoder")
    count = net.supervised_parameter_count()
    print(f"qcnet: {count:,} parameters (official {OFFICIAL_PARAMETERS:,}); SSL decoder "
          f"{sum(p.numel() for p in net.ssl_decoder.parameters()):,}")
    assert abs(count - OFFICIAL_PARAMETERS) <= 0.01 * OFFICIAL_PARAMETERS
    assert isinstance(net, Backbone)
    assert (net.history_steps, net.future_steps, net.num_modes, net.embed_dim) == (50, 60, 6, 128)
    assert net.decoder.chunk * net.num_recurrent_steps == 60 and net.decoder.chunk == 20
    keys = set(net.encoder_state_dict())
    assert keys and all(k.startswith(("map_encoder.", "agent_encoder.")) for k in keys)
    # the SSL decoder is created frozen: fine-tuning never trains it
    assert not any(p.requires_grad for p in net.ssl_decoder.parameters())
    assert all(p.requires_grad for p in net.decoder.parameters())


def test_parity_official_has_the_official_shapes() -> None:
    """parity=official: the official count exactly (raw-angle learnt frequencies, the official vocabularies); the
    switch is checked, and periodic angles cannot be asked for with it."""
    official = build("qcnet", parity="official")
    assert official.supervised_parameter_count() == OFFICIAL_PARAMETERS
    assert official.map_encoder.type_pt_emb.num_embeddings == 17
    assert official.agent_encoder.type_a_emb.num_embeddings == 10
    assert official.agent_encoder.r_t_emb.freqs.weight.shape == (4, 64)  # learnt frequencies for every input
    with pytest.raises(ValueError, match="parity must be one of project, official"):
        build("qcnet32", parity="paper")
    with pytest.raises(ValueError, match="periodic_angles"):
        build("qcnet32", parity="official", periodic_angles=True)
    assert build("qcnet32").parity == "project"


@pytest.mark.parametrize("dataset", ["argoverse2", "argoverse1", "waymo"])
def test_parity_official_reads_every_dataset(scenes: dict[str, Scenario], dataset: str) -> None:
    """The official vocabularies cover every schema value (WOMD's road edges and passing lines included)."""
    torch.manual_seed(0)
    scene = small(scenes[dataset])
    net = build("qcnet32", future_steps=future_of(scene), parity="official").eval()
    batch = net.collate([net.featurize(scene)])
    assert int(batch.pt_type.max()) < net.map_encoder.type_pt_emb.num_embeddings
    assert int(batch.agent_type.max()) < net.agent_encoder.type_a_emb.num_embeddings
    assert set(batch.pl_intersection.tolist()) <= {0, 1, 2}
    with torch.no_grad():
        prediction = net(batch)
    assert torch.isfinite(prediction.trajectories).all()


# --- every dataset ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dataset", ["argoverse2", "argoverse1", "waymo"])
def test_forward_backward_on_each_dataset(scenes: dict[str, Scenario], dataset: str) -> None:
    torch.manual_seed(0)
    scene = small(scenes[dataset])
    net = build("qcnet32", future_steps=future_of(scene)).train()
    batch = net.collate([net.featurize(scene), net.featurize(window(scenes[dataset], 0, net.history_steps))])
    assert batch.pl_position.shape[0] > 0 and batch.pt_position.shape[0] > 0
    prediction = net(batch)
    n, k, f = batch.num_agents, net.num_modes, net.future_steps
    assert prediction.trajectories.shape == (n, k, f, 2) and prediction.logits.shape == (n, k)
    assert bool((prediction.scale > 0).all()) and bool((prediction.proposal_scale > 0).all())
    assert bool(net.has_labels(batch).any())
    loss = net.loss(batch, prediction)
    assert torch.isfinite(loss) and loss.item() != 0.0
    loss.backward()
    grads = {name: p.grad for name, p in net.named_parameters() if p.requires_grad}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values()), dataset
    assert any(float(g.abs().sum()) > 0 for name, g in grads.items() if name.startswith("map_encoder."))
    assert any(float(g.abs().sum()) > 0 for name, g in grads.items() if name.startswith("agent_encoder."))


def test_loss_is_zero_without_labels(scenes: dict[str, Scenario]) -> None:
    net = build("qcnet32")
    batch = net.collate([net.featurize(window(small(scenes["argoverse2"]), 30, net.history_steps))])
    assert not bool(net.has_labels(batch).any())
    loss = net.loss(batch, net(batch))
    assert loss.item() == 0.0 and loss.requires_grad
    with pytest.raises(ValueError, match="its own prediction"):
        net.loss(batch, QCNetPrediction(trajectories=torch.zeros(1), logits=torch.zeros(1)))


# --- the SSL decoder's embedding (the contract checks encode, forward and the default SSL embedding) ----------

def test_the_ssl_decoder_embedding_is_pure_and_se2_invariant(scenes: dict[str, Scenario]) -> None:
    torch.manual_seed(0)
    scene = small(scenes["argoverse2"])
    net = build("qcnet32", ssl_embedding="decoder").eval()
    batch = net.collate([net.featurize(scene)])
    moved = net.collate([net.featurize(transformed(scene, 2.3, (37.0, -12.5)))])
    before = tensors_of(batch)
    with torch.no_grad():
        first, second, other = net.ssl_embedding(batch), net.ssl_embedding(batch), net.ssl_embedding(moved)
    assert first.shape == (batch.num_agents, net.ssl_embed_dim) and net.ssl_embed_dim == 3 * net.embed_dim
    assert torch.equal(first, second)
    torch.testing.assert_close(first, other, atol=1e-3, rtol=0)
    after = batch.tensors()
    for name, value in before.items():
        assert torch.equal(after[name], value), name


# --- SSL embeddings --------------------------------------------------------------------------------------------

def test_ssl_embeddings_and_their_weights(scenes: dict[str, Scenario]) -> None:
    decoder = build("qcnet32", ssl_embedding="decoder")
    agent = build("qcnet32")  # the default
    assert agent.ssl_embedding_kind == "agent"
    assert agent.ssl_decoder is None and agent.ssl_embed_dim == agent.embed_dim
    assert set(agent.ssl_state_dict()) == set(agent.encoder_state_dict())
    keys = set(decoder.ssl_state_dict())
    assert set(decoder.encoder_state_dict()) < keys
    assert {k for k in keys if not k.startswith(("map_encoder.", "agent_encoder."))} == {
        f"ssl_decoder.{k}" for k in decoder.ssl_decoder.state_dict()}
    assert not any(k.startswith("decoder.") for k in keys)
    # the decoder embedding's rows are the query after each recurrent step: later steps are not copies
    with torch.no_grad():
        emb = decoder.eval().ssl_embedding(decoder.collate([decoder.featurize(small(scenes["argoverse2"]))]))
    steps = emb.view(emb.shape[0], 3, -1)
    assert not torch.allclose(steps[:, 0], steps[:, 1]) and not torch.allclose(steps[:, 1], steps[:, 2])
    with pytest.raises(ValueError, match="ssl_embedding"):
        build("qcnet32", ssl_embedding="projector")


# --- loss ------------------------------------------------------------------------------------------------------

def reference_loss(loc_p: np.ndarray, scale_p: np.ndarray, loc_r: np.ndarray, scale_r: np.ndarray,
                   logits: np.ndarray, target: np.ndarray, mask: np.ndarray) -> float:
    """The official objective, one agent and one step at a time (predictors/qcnet.py + losses/)."""
    n, k, f, _ = loc_p.shape

    def nll(loc: np.ndarray, scale: np.ndarray, y: np.ndarray) -> float:  # Laplace, summed over x and y
        scale = np.maximum(scale, 1e-6)
        return float(np.sum(np.log(2 * scale) + np.abs(y - loc) / scale))

    best = [int(np.argmin([sum(np.linalg.norm(loc_p[i, m, t] - target[i, t]) for t in range(f) if mask[i, t])
                           for m in range(k)])) for i in range(n)]
    total = 0.0
    for loc, scale in ((loc_p, scale_p), (loc_r, scale_r)):
        per_step = []
        for t in range(f):
            agents = [i for i in range(n) if mask[i, t]]
            values = [nll(loc[i, best[i], t], scale[i, best[i], t], target[i, t]) for i in agents]
            per_step.append(sum(values) / max(len(agents), 1))
        total += float(np.mean(per_step))
    cls = []
    for i in range(n):
        if mask[i, -1]:
            log_pi = logits[i] - np.log(np.sum(np.exp(logits[i])))
            terms = [log_pi[m] - nll(loc_r[i, m, -1], scale_r[i, m, -1], target[i, -1]) for m in range(k)]
            cls.append(-np.log(np.sum(np.exp(terms))))
    return total + (sum(cls) / max(len(cls), 1))


def test_loss_matches_the_official_formula() -> None:
    gen = torch.Generator().manual_seed(1)
    n, k, f = 12, 3, 7
    loc_p = torch.randn(n, k, f, 2, generator=gen, dtype=torch.float64) * 3
    loc_r = loc_p + torch.randn(n, k, f, 2, generator=gen, dtype=torch.float64) * 3
    scale_p = torch.rand(n, k, f, 2, generator=gen, dtype=torch.float64) + 0.2
    scale_r = torch.rand(n, k, f, 2, generator=gen, dtype=torch.float64) + 0.2
    logits = torch.randn(n, k, generator=gen, dtype=torch.float64)
    target = torch.randn(n, f, 2, generator=gen, dtype=torch.float64) * 3
    mask = torch.rand(n, f, generator=gen) > 0.3
    mask[0, -1], mask[1, -1], mask[:, 2] = False, True, False  # an agent without its last step; a step nobody has
    # the data tells the choices apart: the best proposal mode is not the best refined one for some agents
    l2 = [((x - target[:, None]).norm(dim=-1) * mask[:, None]).sum(-1).argmin(-1) for x in (loc_p, loc_r)]
    assert bool((l2[0] != l2[1]).any())
    terms = qcnet_loss(loc_p, scale_p, loc_r, scale_r, logits, target, mask)
    want = reference_loss(*(x.numpy() for x in (loc_p, scale_p, loc_r, scale_r, logits, target, mask)))
    assert terms["loss"].item() == pytest.approx(want, rel=1e-9)
    assert terms["loss"].item() == pytest.approx(sum(terms[t].item() for t in ("propose", "refine", "cls")))


def test_av1_sample_without_boundaries_and_short_future(scenes: dict[str, Scenario], tmp_path: Path) -> None:
    """AV1: centrelines only (no boundary or crossing points), 30 future steps in 3 chunks of 10."""
    scene = small(scenes["argoverse1"])
    net = build("qcnet32", future_steps=future_of(scene))
    sample = net.featurize(scene)
    assert net.future_steps == 30 and net.decoder.chunk == 10
    assert set(sample.pt_side.tolist()) == {2} and sample.pl_edge_index.shape[1] > 0


# --- Fourier embedding -----------------------------------------------------------------------------------------

def test_fourier_embedding_features() -> None:
    """Plain inputs: the official [cos 2πfx, sin 2πfx, x]; angles: periodic, the same embedding at π and -π (the
    official features jump there)."""
    from smartpretrain.train.backbones.qcnet.layers import FourierEmbedding

    torch.manual_seed(0)
    periodic = FourierEmbedding(2, 8, 4, angles=(1,))
    official = FourierEmbedding(2, 8, 4, angles=(1,), periodic_angles=False)
    x = torch.tensor([[3.0, math.pi - 1e-6], [3.0, -math.pi + 1e-6], [3.0, 0.5]])
    f = periodic.freqs.weight[0]
    features = periodic._features(x)
    want = torch.cat([torch.cos(2 * math.pi * f * 3.0), torch.sin(2 * math.pi * f * 3.0), torch.tensor([3.0])])
    torch.testing.assert_close(features[0][0], want)
    k = torch.arange(1, 5, dtype=torch.float32)
    torch.testing.assert_close(features[1][2], torch.cat([torch.cos(0.5 * k), torch.sin(0.5 * k), torch.zeros(1)]))
    with torch.no_grad():
        out = periodic(x)
        torch.testing.assert_close(out[0], out[1], atol=1e-4, rtol=0)
        # official embedding: the angle within ANGLE_SNAP of ±π is read as -π on both sides
        snapped = official(x)
        torch.testing.assert_close(snapped[0], snapped[1], atol=1e-6, rtol=0)
        raw = official(torch.tensor([[3.0, math.pi - 0.01], [3.0, -math.pi + 0.01]]))
    assert (raw[0] - raw[1]).abs().max() > 1e-2  # the jump the periodic basis removes
    assert periodic.freqs.weight.shape == (1, 4) and official.freqs.weight.shape == (2, 4)


def test_the_model_reads_no_label(scenes: dict[str, Scenario]) -> None:
    """A downstream sample and the same history cut as a window (no future) give the same embeddings and
    predictions: nothing in the model reads the labels (QCNet's own query mask, "has a label", would)."""
    torch.manual_seed(0)
    scene = small(scenes["argoverse2"])
    net = build("qcnet32", ssl_embedding="decoder").eval()
    full = net.collate([net.featurize(scene)])
    cut = net.collate([net.featurize(window(scene, scene.current_step - net.history_steps + 1, net.history_steps))])
    assert full.track_id == cut.track_id and bool(full.y_valid.any()) and not bool(cut.y_valid.any())
    with torch.no_grad():
        assert torch.equal(net.encode(full), net.encode(cut))
        assert torch.equal(net.ssl_embedding(full), net.ssl_embedding(cut))
        a, b = net(full), net(cut)
    assert torch.equal(a.trajectories, b.trajectories) and torch.equal(a.logits, b.logits)


@pytest.mark.parametrize("ssl_embedding", ["decoder", "agent"])
def test_smartpretrain_trains_exactly_the_ssl_weights(ssl_embedding: str) -> None:
    """SmartPretrain trains (and averages) the encoder and, by default, the SSL decoder, which the backbone creates
    frozen; never the supervised decoder."""
    from smartpretrain.train.ssl.wrapper import SmartPretrain

    backbone = build("qcnet32", ssl_embedding=ssl_embedding)
    wrapper = SmartPretrain(backbone)
    trained = {name.removeprefix("backbone.") for name, _ in wrapper.named_trainable_parameters()
               if name.startswith("backbone.")}
    want = {name for name, _ in backbone.named_parameters()
            if name.startswith(("map_encoder.", "agent_encoder.", "ssl_decoder."))}
    assert trained == want == set(wrapper.ssl_parameter_names)
    assert any(n.startswith("ssl_decoder.") for n in want) == (ssl_embedding == "decoder")
    assert wrapper.projector is not None and wrapper.projector[0].in_features == backbone.ssl_embed_dim
