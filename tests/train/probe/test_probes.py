"""The representation probes (train/probe/): each metric against a direct re-computation or a known answer, and the
whole probe on real shards of generated AV2 with encoders built to fail (noise) and to pass (a cheat)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from probe_backbones import CheatingBackbone, NoiseBackbone
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.probe.health import effective_rank, mean_pairwise_cosine
from smartpretrain.train.probe.heldout import HeldOutSet
from smartpretrain.train.probe.linear import ProbeTargets, linear_probe
from smartpretrain.train.probe.probes import probe_targets, run_probes
from smartpretrain.train.probe.retrieval import retrieval_counts
from tiny_backbone import TinyBackbone


@pytest.fixture(scope="module")
def heldout_shards(tmp_path_factory: pytest.TempPathFactory) -> str:
    root = tmp_path_factory.mktemp("probe")
    write_sample(root / "raw" / "val", 12, seed=77, split="val", progress=False)
    items = discover(root / "raw" / "val")["val"]
    convert_split(items, root / "shards", "val", ConvertConfig("argoverse2", shard_size=6, track_filter="all"),
                  progress=False)
    return str(root / "shards")


# --- the metrics ------------------------------------------------------------------------------------------------

def test_retrieval_ranks_by_cosine_and_breaks_ties_at_chance() -> None:
    candidates = torch.eye(4)
    # query 0 is its own candidate; query 1 is closest to candidate 2 (wrong), then to its own candidate 1
    queries = torch.tensor([[1.0, 0, 0, 0], [0, 0.5, 1.0, 0]])
    counts = retrieval_counts(queries, candidates, torch.tensor([0, 1]), ks=(1, 2))
    rates = counts.rates()
    assert rates["retrieval_top1"] == pytest.approx(0.5) and rates["retrieval_top2"] == pytest.approx(1.0)
    assert rates["retrieval_chance_top1"] == pytest.approx(0.25) and rates["retrieval_chance_top2"] == 0.5
    # a collapsed encoder (every embedding the same) scores exactly chance, not 100% nor 0%
    same = torch.ones(5, 3)
    flat = retrieval_counts(same, same, torch.arange(5), ks=(1, 5)).rates()
    assert flat["retrieval_top1"] == pytest.approx(0.2) and flat["retrieval_top5"] == pytest.approx(1.0)
    assert flat["retrieval_top1"] == pytest.approx(flat["retrieval_chance_top1"])


def test_effective_rank_and_mean_cosine_against_direct_formulas() -> None:
    rng = np.random.default_rng(0)
    cloud = torch.tensor(rng.standard_normal((4000, 8)))
    assert effective_rank(cloud) > 7.8  # isotropic: close to D
    line = torch.tensor(rng.standard_normal((500, 1)) * rng.standard_normal((1, 8)))
    assert effective_rank(line) == pytest.approx(1.0, abs=1e-6)  # rank one
    x = torch.tensor(rng.standard_normal((50, 6)) + 0.7)
    z = torch.nn.functional.normalize(x, dim=-1)
    cos = z @ z.T
    direct = (cos.sum() - cos.diagonal().sum()) / (50 * 49)
    assert mean_pairwise_cosine(x) == pytest.approx(float(direct), rel=1e-9)
    assert mean_pairwise_cosine(torch.ones(7, 4)) == pytest.approx(1.0)
    singular = torch.linalg.svdvals(x - x.mean(0))
    p = singular / singular.sum()
    assert effective_rank(x) == pytest.approx(float(torch.exp(-(p * p.log()).sum())), rel=1e-9)


def test_linear_probe_recovers_a_linear_future_and_reports_constant_velocity() -> None:
    rng = np.random.default_rng(1)
    m, d = 400, 10
    x = rng.standard_normal((m, d))
    weights = rng.standard_normal((d, 6))
    truth = (x @ weights).reshape(m, 3, 2)
    cv = truth + rng.standard_normal(truth.shape)  # constant velocity off by ~1.25 m per point
    targets = ProbeTargets(x, truth, cv, np.arange(m) % 20)
    out = linear_probe(targets, (1.0, 2.0, 3.0))
    assert out["probe_ade"] < 0.01 and out["probe_cv_error_removed"] > 0.99
    assert out["cv_ade"] == pytest.approx(float(np.linalg.norm(cv - truth, axis=-1).mean()))
    # an embedding unrelated to the future: the probe predicts about the mean and removes nothing
    noise = ProbeTargets(rng.standard_normal((m, d)), truth, truth + 0.1 * rng.standard_normal(truth.shape),
                         np.arange(m) % 20)
    assert linear_probe(noise, (1.0, 2.0, 3.0))["probe_cv_error_removed"] < 0


# --- the whole probe, on shards ---------------------------------------------------------------------------------

def test_noise_encoder_is_at_chance_and_no_better_than_constant_velocity(heldout_shards: str) -> None:
    heldout = HeldOutSet.load([heldout_shards], 10, limit=12)
    assert len(heldout.scenarios) == 12 and len(heldout.pairs) == 12
    values = run_probes(NoiseBackbone(), heldout, batch_size=4)
    assert values["retrieval_queries"] > 50
    assert values["retrieval_top1"] < 3 * values["retrieval_chance_top1"] + 0.02
    assert values["retrieval_top5"] < 3 * values["retrieval_chance_top5"] + 0.05
    assert values["probe_cv_error_removed"] < 0 and values["probe_ade"] > values["cv_ade"]
    assert values["effective_rank"] > 0.8 * values["embed_dim"]
    assert abs(values["mean_pairwise_cos"]) < 0.05


def test_cheating_encoder_is_near_perfect(heldout_shards: str) -> None:
    heldout = HeldOutSet.load([heldout_shards], 10, limit=12)
    values = run_probes(CheatingBackbone(), heldout, batch_size=4)
    assert values["retrieval_top1"] > 0.99 and values["retrieval_top5"] == pytest.approx(1.0)
    assert values["probe_cv_error_removed"] > 0.98 and values["probe_ade"] < 0.05


def test_a_trained_like_encoder_lands_between_and_the_mode_is_restored(heldout_shards: str) -> None:
    heldout = HeldOutSet.load([heldout_shards], 10, limit=12)
    torch.manual_seed(0)
    backbone = TinyBackbone(history_steps=10, future_steps=30)
    backbone.train()
    values = run_probes(backbone, heldout, batch_size=4)
    assert backbone.training  # probing does not leave the model in eval mode
    noise = run_probes(NoiseBackbone(), heldout, batch_size=4)
    # even a random MLP of each agent's own history tells agents apart better than noise, short of the cheat
    assert noise["retrieval_top1"] + 0.05 < values["retrieval_top1"] < 0.9
    assert set(values) == set(noise)


def test_probe_targets_read_no_future_into_the_constant_velocity(heldout_shards: str) -> None:
    heldout = HeldOutSet.load([heldout_shards], 10, limit=4)
    backbone = TinyBackbone(history_steps=10, future_steps=30)
    scenarios = heldout.scenarios
    batch = backbone.collate([backbone.featurize(s) for s in scenarios])
    rows, truth, cv, scene = probe_targets(backbone.agent_index(batch), scenarios, heldout)
    assert len(rows) > 10
    # an independent re-computation for one agent, straight from the scenario
    index = backbone.agent_index(batch)
    i = int(rows[0])
    s = scenarios[int(index.scene[i])]
    r = s.track_id.index(index.track_id[i])
    c = s.current_step
    prev = np.flatnonzero(s.valid[r, :c])[-1]
    v = (s.position[r, c, :2] - s.position[r, prev, :2]) / (c - prev)
    h = float(index.heading[i])
    rot = np.array([[math.cos(h), math.sin(h)], [-math.sin(h), math.cos(h)]])
    assert np.allclose(cv[0], np.stack([rot @ (v * k) for k in (10, 20, 30)]), atol=1e-4)
    assert np.allclose(truth[0], np.stack([rot @ (s.position[r, c + k, :2] - s.position[r, c, :2])
                                           for k in (10, 20, 30)]), atol=1e-4)
    # the future moved: truth changes, constant velocity does not
    for sc in scenarios:
        moved = sc.position.copy()
        moved[:, sc.current_step + 1:] += 5.0
        sc.position = moved
    _, truth2, cv2, _ = probe_targets(backbone.agent_index(batch), scenarios, heldout)
    assert np.allclose(cv2, cv) and not np.allclose(truth2, truth)


def test_heldout_set_is_fixed_and_counts_what_it_cannot_use(heldout_shards: str, tmp_path: Path) -> None:
    a = HeldOutSet.load([heldout_shards], 10, limit=6)
    b = HeldOutSet.load([heldout_shards], 10, limit=6)
    assert [p.start for p in a.pairs] == [p.start for p in b.pairs]
    assert [s.scenario_id for s in a.scenarios] == [s.scenario_id for s in b.scenarios]
    # windows of 60 steps: two never fit in AV2's 110, so retrieval has nothing and says why
    long = HeldOutSet.load([heldout_shards], 60, limit=6)
    assert long.pairs == [] and long.skipped["retrieval: too short for two windows"] == 6
    with pytest.raises(ValueError, match="at least 2"):
        HeldOutSet.load([heldout_shards], 10, limit=1)
