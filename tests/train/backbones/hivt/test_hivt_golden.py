"""This project's HiVT-64 (built with parity=official, the same network as the default) against the official HiVT
modules' outputs on three scenes (../shared/golden, README there): the official weights mapped onto our module names
by hivt/official.py (what `sp-train import-checkpoint --format hivt` uses), the official inputs given to the model as
a HiVTBatch (not through featurize, whose frame choice is this project's own), and every output compared at float32
precision.

A bug that keeps the parameter count and the rotation invariance (e.g. neighbours in their own frame instead of
the centre agent's, the gate reading the wrong input, the decoder's concatenation order) changes these numbers."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from smartpretrain.train.backbones.hivt import HiVT
from smartpretrain.train.backbones.hivt.features import HiVTBatch
from smartpretrain.train.backbones.hivt.official import OFFICIAL_CHECKPOINT
from smartpretrain.train.backbones.layers.graph import radius

GOLDEN = Path(__file__).resolve().parents[4] / ".." / "shared" / "golden" / "hivt64_official.pt"
TOLERANCE = 1e-5

@pytest.fixture(scope="module")
def golden() -> dict:
    if not GOLDEN.is_file():
        pytest.skip(f"official HiVT golden outputs not found at {GOLDEN.resolve()} (kept outside the repository, "
                    f"in ../shared/golden)")
    return torch.load(GOLDEN, map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def model(golden: dict) -> HiVT:
    config = golden["config"]
    assert (config["embed_dim"], config["historical_steps"], config["future_steps"], config["num_modes"]) == (
        64, 20, 30, 6)
    hivt = HiVT(embed_dim=64, history_steps=20, future_steps=30, num_modes=6, num_heads=config["num_heads"],
                num_temporal_layers=config["num_temporal_layers"], num_global_layers=config["num_global_layers"],
                local_radius=float(config["local_radius"]), parity="official")
    mapped = OFFICIAL_CHECKPOINT.to_project(golden["state_dict"])  # the importer's mapping (hivt/official.py)
    own = hivt.state_dict()
    assert sorted(mapped) == sorted(own), "the name mapping does not cover both models"
    for name, value in mapped.items():
        assert value.shape == own[name].shape, name
    hivt.load_state_dict(mapped, strict=True)
    return hivt.eval()


def batch_of(inputs: dict) -> HiVTBatch:
    """The official TemporalData fields as one scene of our batch. Lane positions are not among them: each lane
    segment's start is its lane-actor vector plus that actor's position at the current step (lanes without an
    edge are put far away, so they get none here either)."""
    n, h = int(inputs["num_nodes"]), inputs["x"].shape[1]
    padding = inputs["padding_mask"]
    valid = ~padding[:, :h]
    positions = inputs["positions"][:, :h]
    last = torch.where(valid, torch.arange(h), -1).max(dim=1).values.clamp(min=0)
    lanes = inputs["lane_vectors"].shape[0]
    lane_positions = torch.full((lanes, 2), 1e6)
    lane, actor = inputs["lane_actor_index"]
    lane_positions[lane] = inputs["lane_actor_vectors"] + positions[actor, h - 1]
    return HiVTBatch(
        track_id=[str(i) for i in range(n)], x=inputs["x"], positions=positions, valid=valid,
        bos=inputs["bos_mask"], origin=positions[torch.arange(n), last], heading=inputs["rotate_angles"],
        current_valid=~padding[:, h - 1], y=inputs["y"], y_valid=~padding[:, h:],
        agent_type=torch.zeros(n, dtype=torch.long),
        lane_positions=lane_positions, lane_vectors=inputs["lane_vectors"],
        lane_is_intersection=inputs["is_intersections"].long(), lane_turn_direction=inputs["turn_directions"].long(),
        lane_traffic_control=inputs["traffic_controls"].long(), scenario_ids=["golden"],
        agent_batch=torch.zeros(n, dtype=torch.long), agent_ptr=torch.tensor([0, n]),
        lane_batch=torch.zeros(lanes, dtype=torch.long))


@pytest.mark.parametrize("case", [0, 1, 2])
def test_hivt64_matches_the_official_modules(golden: dict, model: HiVT, case: int) -> None:
    expected = golden["cases"][case]
    batch = batch_of(expected["inputs"])
    # the batch is the official one: the same lane-actor edges come out of our radius query
    src, dst = radius(batch.lane_positions, batch.origin, model.local_radius, dst_mask=batch.current_valid)
    official = expected["inputs"]["lane_actor_index"]
    assert sorted(zip(src.tolist(), dst.tolist())) == sorted(zip(*official.tolist()))
    with torch.no_grad():
        local, cos, sin = model._local(batch)
        global_embedding = model.global_interactor(local, batch, cos, sin)
        prediction = model._predict(global_embedding, local)  # forward()'s path, without a second local pass
        # The official loss module trains on every agent with a valid future; that an agent observed once gets
        # no label is the official preprocessing's rule, which HiVT.has_labels applies (not these inputs).
        model.has_labels = lambda b: b.y_valid.any(dim=-1)  # type: ignore[method-assign]
        try:
            loss = model.loss(batch, prediction)
        finally:
            del model.has_labels  # the class's method again
    n = batch.num_agents
    per_mode = model.decoder.multihead_proj(global_embedding).view(n, 6, 64).transpose(0, 1)  # official [6, N, D]
    y_hat = expected["y_hat"]  # [6, N, 30, 4]: loc, scale
    for name, ours, theirs in (
        ("local_embed", local, expected["local_embed"]),
        ("global_embed", per_mode, expected["global_embed"]),
        ("loc", prediction.trajectories.transpose(0, 1), y_hat[..., :2]),
        ("scale", prediction.scale.transpose(0, 1), y_hat[..., 2:]),
        ("pi", prediction.logits, expected["pi"]),
        ("loss", loss, expected["loss"]),
    ):
        assert ours.shape == theirs.shape, name
        torch.testing.assert_close(ours, theirs, rtol=0, atol=TOLERANCE, msg=name)
