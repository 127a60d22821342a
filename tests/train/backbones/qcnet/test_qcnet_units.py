"""QCNet's pieces against hand-computed answers, for bugs the invariance and golden tests could let through in a
model family of another size: the relative encoding's columns on hand-made poses, the temporal edges' gaps, and that
each mode's refinement is built from its own mode's proposal."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from smartpretrain.convert.argoverse2.read import read_scenario
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.train.backbones import build
from smartpretrain.train.backbones.qcnet.encoder import AgentEncoder
from smartpretrain.train.backbones.qcnet.relative import relative_encoding

AGENT_ARRAYS = ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty", "position", "heading",
                "velocity", "size", "valid", "heading_valid", "velocity_valid")


@pytest.mark.parametrize("guarded", [True, False], ids=["project", "official"])
def test_relative_encoding_on_hand_made_poses(guarded: bool) -> None:
    """Receivers (destinations) and neighbours (sources) with known distance, bearing and heading difference."""
    dst_pos = torch.tensor([[1.0, 1.0], [0.0, 0.0], [5.0, -2.0]], dtype=torch.float64)
    dst_heading = torch.tensor([math.pi / 2, 3.0, 0.0], dtype=torch.float64)
    src_pos = torch.tensor([[1.0, 3.0], [-1.0, 0.0], [5.0, -5.0]], dtype=torch.float64)
    src_heading = torch.tensor([math.pi, -3.0, -0.5], dtype=torch.float64)
    edges = torch.tensor([[0, 1, 2], [0, 1, 2]])
    r = relative_encoding(src_pos, src_heading, dst_pos, dst_heading, edges, time_delta=torch.tensor([-1, -4, 0]),
                          guarded=guarded)
    # 0: 2 m straight ahead of a receiver facing +y, turned a quarter to its left;
    # 1: 1 m along -x (direction π, π - 3 to the left of a receiver at heading 3), heading -3 = 2π - 6 to the
    #    left of 3 (across ±π: the difference is wrapped);
    # 2: 3 m to the right of a receiver facing +x, turned 0.5 to its right.
    expected = torch.tensor([[2.0, 0.0, math.pi / 2, -1.0],
                             [1.0, math.pi - 3.0, 2 * math.pi - 6.0, -4.0],
                             [3.0, -math.pi / 2, -0.5, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(r, expected, rtol=0, atol=1e-12)


def test_temporal_edges_span_exactly_the_time_span() -> None:
    """All steps valid: every agent's step s sends to every later step t with t − s in 1..time_span, nothing else."""
    span, n, h = 4, 3, 9
    encoder = AgentEncoder(dim=8, num_heads=1, head_dim=8, num_bands=2, num_layers=1, dropout=0.0, time_span=span,
                           pl2a_radius=10.0, a2a_radius=10.0)
    edges, gap = encoder.temporal_edges(torch.ones(n, h, dtype=torch.bool))
    src, dst = edges
    assert torch.equal(dst - src, gap)
    assert torch.equal(src // h, dst // h)  # the same agent
    got = sorted(zip(src.tolist(), dst.tolist()))
    want = sorted((a * h + s, a * h + s + k) for a in range(n) for k in range(1, span + 1) for s in range(h - k))
    assert got == want
    assert set(gap.tolist()) == set(range(1, span + 1))
    # a hole: no edge into or out of the unobserved step
    mask = torch.ones(n, h, dtype=torch.bool)
    mask[1, 4] = False
    edges, _ = encoder.temporal_edges(mask)
    assert not (edges == 1 * h + 4).any()


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):
    """qcnet32 and one generated AV2 scene encoded once: (model, decoder inputs)."""
    path = write_sample(tmp_path_factory.mktemp("qcnet-units") / "train", 1, 3, progress=False)[0]
    scenario = read_scenario(path, "train", ConvertConfig("argoverse2", track_filter="all"))[0]
    rows = np.flatnonzero(scenario.valid[:, scenario.current_step])[:8]  # a few agents: the decoder is the point
    scenario = scenario.replace(track_id=[scenario.track_id[i] for i in rows],
                                **{name: getattr(scenario, name)[rows] for name in AGENT_ARRAYS})
    torch.manual_seed(0)
    net = build("qcnet32", future_steps=60).double().eval()
    batch = net.collate([net.featurize(scenario)])
    with torch.no_grad():
        x_a, x_pl = net._scene(batch)
    return net, (net._graph(batch), x_a, x_pl)


def _perturb_mode(scene, mode: int | None) -> dict[str, torch.Tensor]:
    """Decoder outputs and the refinement's GRU state, with `mode`'s proposal moved (its proposal head's output
    shifted in every recurrent step; None: unchanged)."""
    net, inputs = scene
    decoder, k = net.decoder, net.num_modes
    seen: dict[str, torch.Tensor] = {}

    def shift(module, args, output):
        if mode is None:
            return output
        rows = torch.arange(output.shape[0]) % k == mode
        return output + 0.5 * rows.unsqueeze(-1).to(output.dtype)

    hooks = [decoder.to_loc_propose_pos.register_forward_hook(shift),
             decoder.traj_emb.register_forward_hook(lambda m, i, o: seen.__setitem__("query", o[1].squeeze(0)))]
    try:
        with torch.no_grad():
            out = decoder(*inputs)
    finally:
        for hook in hooks:
            hook.remove()
    return {"propose": out.loc_propose, "refine": out.loc_refine, "query": seen["query"]}


@pytest.mark.parametrize("mode", [0, 3])
def test_a_modes_proposal_feeds_only_its_own_refinement(scene, mode: int) -> None:
    """Moving mode q's proposal moves mode q's refinement query (the GRU over the embedded proposal) and no other
    mode's; the modes mix afterwards only through the refinement's attention among an agent's queries."""
    base, moved = _perturb_mode(scene, None), _perturb_mode(scene, mode)
    k = scene[0].num_modes
    others = [q for q in range(k) if q != mode]
    assert torch.equal(base["propose"][:, others], moved["propose"][:, others])
    assert not torch.allclose(base["propose"][:, mode], moved["propose"][:, mode])
    rows = torch.arange(base["query"].shape[0]) % k
    assert torch.equal(base["query"][rows != mode], moved["query"][rows != mode])
    assert (base["query"][rows == mode] - moved["query"][rows == mode]).abs().max() > 1e-3


def test_the_refinement_is_an_offset_to_its_own_modes_proposal(scene) -> None:
    """With the refinement head's output layer zeroed, each mode's refined trajectory is its own proposal."""
    head = scene[0].decoder.to_loc_refine_pos[-1]
    saved = head.weight.detach().clone(), head.bias.detach().clone()
    try:
        with torch.no_grad():
            head.weight.zero_()
            head.bias.zero_()
        out = _perturb_mode(scene, None)
    finally:
        with torch.no_grad():
            head.weight.copy_(saved[0])
            head.bias.copy_(saved[1])
    assert torch.equal(out["refine"], out["propose"])
    assert (out["propose"] - out["propose"].roll(1, dims=1)).abs().max() > 1e-3  # the modes do differ
