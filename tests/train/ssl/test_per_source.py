"""Losses per source dataset: on a batch that interleaves two datasets, `tcl/<dataset>` and `trl/<dataset>` equal
Eq. 1 and the L1 computed by hand over that dataset's agents (the negatives staying the whole batch), their
count-weighted mean is the total, and the total is unchanged by the split; the MAE's terms likewise per dataset;
the released variant's TCL in the wrapper is `tcl_loss(..., scale=2τ)` on the wrapper's own embeddings."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from smartpretrain.train.data.pair_batch import collate_pair_batch
from smartpretrain.train.data.sources import run_sources, source_codes
from smartpretrain.train.data.views import pair_at
from smartpretrain.train.runtime.launch import Launch
from smartpretrain.train.runtime.per_source import SourceTally
from smartpretrain.train.ssl.tcl import tcl_loss
from smartpretrain.train.ssl.wrapper import SmartPretrain
from test_ssl import SMALL, H, make_scenario
from tiny_backbone import TinyBackbone

ONE_PROCESS = Launch(torch.device("cpu"), 0, 1)
DATASETS = ("argoverse2", "waymo")


def mixed_pairs(num: int = 6) -> list:
    """Pairs whose scenarios alternate between the two datasets (a swap of codes cannot go unseen)."""
    pairs = []
    for i in range(num):
        scenario = dataclasses.replace(make_scenario(40 + i), dataset=DATASETS[i % 2], scenario_id=f"mix-{i}")
        pair = pair_at(scenario, 0, 20 + (i % 3) * 5, H)
        assert pair is not None
        pairs.append(pair)
    return pairs


def eq1_terms(z: torch.Tensor, zp: torch.Tensor, tau: float) -> list[float]:
    """ℓ_i of Eq. 1 for every agent of the batch, with python loops and math."""
    def r(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a @ b) / (a.norm() * b.norm()))

    n, out = z.shape[0], []
    for i in range(n):
        intra = sum(math.exp(r(z[i], z[j]) / tau) for j in range(n) if j != i)
        inter = sum(math.exp(r(z[i], zp[j]) / tau) for j in range(n))
        out.append(-math.log(math.exp(r(z[i], zp[i]) / tau) / (intra + inter)))
    return out


def per_source_row(out: dict[str, torch.Tensor], sources: tuple[str, ...]) -> dict[str, float]:
    tally = SourceTally(sources)
    tally.add(out)
    return tally.row(ONE_PROCESS)


@pytest.fixture()
def model() -> SmartPretrain:
    torch.manual_seed(0)
    return SmartPretrain(TinyBackbone(history_steps=H), **SMALL).eval()  # eval: BatchNorm the same on every call


def test_per_source_losses_equal_eq1_and_l1_over_each_datasets_agents(model: SmartPretrain) -> None:
    pairs = mixed_pairs()
    batch = collate_pair_batch(model.backbone, pairs, sources=DATASETS)
    with torch.no_grad():
        out = model(batch)
        h = model.backbone.ssl_embedding(batch.anchor)[batch.anchor_rows]
        z = model.predictor(model.projector(h))
        zp = model.momentum_projector(model.momentum_backbone.ssl_embedding(batch.target)[batch.target_rows])
        error = (model.reconstruct(batch) - batch.recon_target).abs().mean(dim=(1, 2))
    terms = eq1_terms(z.double(), zp.double(), model.tau)  # each against the negatives of the whole batch
    dataset_of_agent = [pairs[int(s)].anchor.dataset for s in batch.scene]  # from the pairs, not the codes
    row = per_source_row(out, batch.sources)
    for dataset in DATASETS:
        mine = [i for i, d in enumerate(dataset_of_agent) if d == dataset]
        assert row[f"count/{dataset}"] == len(mine) > 0
        tcl = sum(terms[i] for i in mine) / len(mine)
        trl = float(error[mine].mean())
        assert row[f"tcl/{dataset}"] == pytest.approx(tcl, rel=1e-5)
        assert row[f"trl/{dataset}"] == pytest.approx(trl, rel=1e-5)
        assert row[f"loss/{dataset}"] == pytest.approx(tcl + model.lam * trl, rel=1e-5)
    assert row["tcl/argoverse2"] != pytest.approx(row["tcl/waymo"], rel=1e-3)  # the test can see a swap
    assert row["trl/argoverse2"] != pytest.approx(row["trl/waymo"], rel=1e-3)
    counts = [row[f"count/{d}"] for d in DATASETS]
    for term in ("tcl", "trl", "loss"):
        weighted = sum(c * row[f"{term}/{d}"] for c, d in zip(counts, DATASETS)) / sum(counts)
        assert weighted == pytest.approx(float(out[term]), rel=1e-6), term


def test_the_total_loss_does_not_depend_on_the_source_table(model: SmartPretrain) -> None:
    """Bitwise: the split per source only reads the per-agent terms, it never enters the reduction."""
    pairs = mixed_pairs()
    one = model(collate_pair_batch(model.backbone, pairs, sources=DATASETS))
    other = model(collate_pair_batch(model.backbone, pairs, sources=("waymo", "argoverse1", "argoverse2")))
    for term in ("loss", "tcl", "trl"):
        assert torch.equal(one[term], other[term]), term
    assert per_source_row(one, DATASETS)["tcl/waymo"] == pytest.approx(
        per_source_row(other, ("waymo", "argoverse1", "argoverse2"))["tcl/waymo"], rel=1e-6)


def test_a_source_absent_from_the_steps_logs_no_value_and_the_counts_add_over_steps(model: SmartPretrain) -> None:
    sources = ("argoverse1", *DATASETS)
    batch = collate_pair_batch(model.backbone, mixed_pairs(), sources=sources)
    tally = SourceTally(sources)
    outs = [model(batch), model(collate_pair_batch(model.backbone, mixed_pairs(2), sources=sources))]
    for out in outs:
        tally.add(out)
    row = tally.row(ONE_PROCESS)
    assert not any(key.endswith("/argoverse1") for key in row)  # absent: no cell, not a 0
    first, second = (per_source_row(out, sources) for out in outs)
    for dataset in DATASETS:
        n1, n2 = first[f"count/{dataset}"], second[f"count/{dataset}"]
        assert row[f"count/{dataset}"] == n1 + n2
        assert row[f"tcl/{dataset}"] == pytest.approx((n1 * first[f"tcl/{dataset}"] + n2 * second[f"tcl/{dataset}"])
                                                      / (n1 + n2), rel=1e-6)
    assert tally.row(ONE_PROCESS) == {}  # the tally starts again after a row


def test_codes_follow_the_run_table_and_an_unknown_dataset_is_named() -> None:
    assert source_codes(["waymo", "argoverse2", "waymo"], DATASETS).tolist() == [1, 0, 1]
    with pytest.raises(ValueError, match="argoverse1 of a batch are not among the run's sources argoverse2, waymo"):
        source_codes(["argoverse1"], DATASETS)

    class Set:
        def __init__(self, dataset: str) -> None:
            self.manifest = {"dataset": dataset}

    class Stream:
        sets = [Set("waymo"), Set("argoverse2"), Set("waymo")]

    assert run_sources(Stream()) == ("waymo", "argoverse2")


@pytest.mark.parametrize("tau", [0.07, 0.2])
def test_released_tcl_in_the_wrapper_is_tcl_loss_scaled_by_two_tau_on_its_own_embeddings(tau: float) -> None:
    """The wrapper's own query, positive and intra-window keys, captured where they leave its heads."""
    torch.manual_seed(1)
    model = SmartPretrain(TinyBackbone(history_steps=H), **{**SMALL, "variant": "released", "tau": tau})
    model.train()
    seen: dict[str, list[torch.Tensor]] = {"predictor": [], "momentum_projector": []}
    for name in seen:
        getattr(model, name).register_forward_hook(lambda _m, _i, output, name=name: seen[name].append(output))
    out = model(collate_pair_batch(model.backbone, mixed_pairs()))
    (z,), (k_target, k_anchor) = seen["predictor"], seen["momentum_projector"]
    want = tcl_loss(z, k_target, tau, intra=k_anchor, scale=2 * tau)
    assert float(out["tcl"].detach()) == pytest.approx(float(want.detach()), rel=1e-6)
    assert float(out["tcl"]) != pytest.approx(float(tcl_loss(z, k_target, tau, intra=k_anchor).detach()), rel=1e-2)


@pytest.fixture(scope="module")
def mixed_scenes(tmp_path_factory: pytest.TempPathFactory) -> list:
    """Generated AV2 scenes, labelled alternately as the two datasets."""
    from smartpretrain.convert.argoverse2.read import read_scenario
    from smartpretrain.convert.argoverse2.write import write_sample
    from smartpretrain.convert.config import ConvertConfig

    folder = tmp_path_factory.mktemp("mae-mix") / "train"
    config = ConvertConfig("argoverse2", track_filter="all")
    scenes = [read_scenario(p, "train", config)[0] for p in write_sample(folder, 4, 23, progress=False)]
    return [dataclasses.replace(s, dataset=DATASETS[i % 2]) for i, s in enumerate(scenes)]


def test_mae_terms_per_source_equal_their_means_over_each_datasets_hidden_points(mixed_scenes: list) -> None:
    from smartpretrain.train.backbones import build
    from smartpretrain.train.mae.model import GROUPS, MaskedAutoencoder
    from smartpretrain.train.mae.objective import collate_scenes
    from torch.nn import functional as F

    torch.manual_seed(0)
    mae = MaskedAutoencoder(build("forecast_mae32"), decoder_depth=1).eval()
    batch = collate_scenes(mae.backbone, mixed_scenes, sources=DATASETS)
    with torch.no_grad():
        torch.manual_seed(7)
        out = mae(batch.scenes, scene_source=batch.source, num_sources=len(DATASETS))
        torch.manual_seed(7)  # the same masks again, then the model's pieces; the reduction is the test's own
        tokens = mae.backbone.tokens(batch.scenes)
        visible = mae.visible(tokens)
        reconstruction = mae.decode(tokens, mae.backbone.encode_tokens(tokens.only(visible)), visible)
        targets = mae.backbone.token_targets(batch.scenes)
    dataset_of_scene = [s.dataset for s in mixed_scenes]
    row = per_source_row(out, DATASETS)
    weights = dict(zip(("future", "history", "lane"), mae.loss_weights))
    for dataset in DATASETS:
        total = 0.0
        for g in GROUPS:
            mine = torch.tensor([dataset_of_scene[int(s)] == dataset for s in tokens.scene[g]])
            hidden = tokens.valid[g] & ~visible[g] & mine
            chosen = hidden[:, None] & targets[g][1]
            p, t = reconstruction[g][chosen], targets[g][0][chosen]
            want = float(F.l1_loss(p, t) if g != "lane" else F.mse_loss(p, t)) if len(p) else None
            assert row.get(f"{g}_loss/{dataset}") == (None if want is None else pytest.approx(want, rel=1e-5)), g
            total += weights[g] * (want or 0.0)
        assert row[f"loss/{dataset}"] == pytest.approx(total, rel=1e-5)
        assert row[f"count/{dataset}"] == dataset_of_scene.count(dataset)
    assert row["history_loss/argoverse2"] != pytest.approx(row["history_loss/waymo"], rel=1e-3)
    for g in GROUPS:  # every hidden point of the batch is in exactly one source: the pooled mean is the total
        pooled = out[f"source_sum/{g}_loss"].sum() / out[f"source_count/{g}_loss"].sum()
        assert float(pooled) == pytest.approx(float(out[f"{g}_loss"]), rel=1e-5), g
