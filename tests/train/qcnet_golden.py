"""The official QCNet golden file (../shared/golden/qcnet_official.pt, README there) for the tests that use it: its
official weights and its inputs as a QCNetSample. Shared by the QCNet golden test and the import-checkpoint test."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from smartpretrain.train.backbones.qcnet.features import QCNetSample

GOLDEN = Path(__file__).resolve().parents[2] / ".." / "shared" / "golden" / "qcnet_official.pt"
HISTORY = 50  # the official AV2 configuration (the tests check it against the file's config)


def load_golden() -> dict:
    if not GOLDEN.is_file():
        pytest.skip(f"official QCNet golden outputs not found at {GOLDEN.resolve()} (kept outside the repository, "
                    f"in ../shared/golden)")
    return torch.load(GOLDEN, map_location="cpu", weights_only=True)


def official_weights(golden: dict) -> dict[str, torch.Tensor]:
    """The official state dict under its official names: int8 codes times a power of two per tensor (exact in
    float32)."""
    return {name: q.float() * 2.0 ** float(golden["state_dict_exponent"][name])
            for name, q in golden["state_dict"].items()}


def observed_steps(agent: dict) -> torch.Tensor:
    """[N, 110] whether the official store holds a state at the step (it writes position, heading and velocity
    there and zeros elsewhere; all three are zero only where nothing was observed: the scene origin is the focal
    agent's position at the current step, so a position alone can be (0, 0))."""
    return ((agent["position"][..., :2] != 0).any(-1) | (agent["heading"] != 0)
            | (agent["velocity"][..., :2] != 0).any(-1))


def sample_of(inputs: dict, name: str) -> QCNetSample:
    """The official HeteroData stores as one scene of the project's batch (float64). The query rule is the
    official one here (`current_valid` = has a future label), to reproduce its outputs; the project's own
    featurize keeps the causal rule (observed at the current step) under parity=official too."""
    agent, polygon, point = inputs["agent"], inputs["map_polygon"], inputs["map_point"]
    h = HISTORY
    n = int(agent["num_nodes"])
    position = agent["position"][..., :2].double()
    y_valid = agent["predict_mask"][:, h:]
    return QCNetSample(
        scenario_id=name, track_id=[str(i) for i in range(n)],
        positions=position[:, :h], headings=agent["heading"][:, :h].double(),
        velocities=agent["velocity"][:, :h, :2].double(), valid=observed_steps(agent)[:, :h],
        step_valid=agent["valid_mask"][:, :h], agent_type=agent["type"].long(),
        origin=position[:, h - 1], heading=agent["heading"][:, h - 1].double(),
        current_valid=y_valid.any(-1), y=agent["target"][..., :2].double(), y_valid=y_valid,
        pl_position=polygon["position"][:, :2].double(), pl_orientation=polygon["orientation"].double(),
        pl_type=polygon["type"].long(), pl_intersection=polygon["is_intersection"].long(),
        pt_position=point["position"][:, :2].double(), pt_orientation=point["orientation"].double(),
        pt_magnitude=point["magnitude"].double(), pt_type=point["type"].long(), pt_side=point["side"].long(),
        pt_polygon=inputs["map_point_to_map_polygon"]["edge_index"][1],
        pl_edge_index=inputs["map_polygon_to_map_polygon"]["edge_index"],
        pl_edge_type=inputs["map_polygon_to_map_polygon"]["type"].long())
