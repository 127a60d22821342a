"""The past never sees the future, in every backbone: featurizing a scenario with every step after its current
step deleted gives the same sample as the full scenario, except the fields the backbone names as labels.

"Deleted" is what a test split looks like: agents observed only after the current step are gone, later steps
are unobserved and zero, the scenario ends at the current step. The test runs for every registered backbone
(a new one is covered the day it registers) and for each option that changes what a model reads, on generated
AV2/AV1/WOMD/Lyft/INTERACTION scenes and on the real samples when they are present. Comparing the featurized
samples covers the agent set, its order, each agent's frame and every input tensor at once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from smartpretrain.convert.argoverse1.city_map import map_fingerprint
from smartpretrain.convert.argoverse1.read import read_scenario as read_av1
from smartpretrain.convert.argoverse1.write import write_sample as write_av1
from smartpretrain.convert.argoverse2.read import read_scenario as read_av2
from smartpretrain.convert.argoverse2.write import write_sample as write_av2
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.interaction.layout import discover as discover_interaction
from smartpretrain.convert.interaction.read import read_scenario as read_interaction
from smartpretrain.convert.interaction.write import write_recordings as write_interaction
from smartpretrain.convert.lyft.read import read_scenario as read_lyft
from smartpretrain.convert.lyft.write import write_sample as write_lyft
from smartpretrain.convert.waymo.discover import discover as discover_womd
from smartpretrain.convert.waymo.read import read_scenario as read_womd
from smartpretrain.convert.waymo.write import write_sample as write_womd
from smartpretrain.schema import Scenario, validate
from smartpretrain.train.backbones import build, registry
from tiny_backbone import TinyBackbone

# Per-agent, per-step arrays: after the current step they are deleted (zero / unobserved).
_STEP_ARRAYS = ("position", "heading", "velocity", "size", "valid", "heading_valid", "velocity_valid")
_AGENT_ARRAYS = ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty")


def without_future(scenario: Scenario) -> Scenario:
    """The scenario as its dataset's test split would hold it: history only, future agents gone."""
    stop = scenario.current_step + 1
    rows = np.flatnonzero(scenario.valid[:, :stop].any(axis=1))
    arrays: dict[str, np.ndarray] = {}
    for name in _STEP_ARRAYS:
        value = getattr(scenario, name)[rows].copy()
        value[:, stop:] = 0
        arrays[name] = value
    for name in _AGENT_ARRAYS:
        arrays[name] = getattr(scenario, name)[rows].copy()
    signal_state = scenario.signal_state.copy()
    signal_state[stop:] = 0
    return scenario.replace(track_id=[scenario.track_id[i] for i in rows], num_native_steps=stop,
                            signal_state=signal_state, **arrays)


def flatten(value: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(path, leaf) pairs of a sample made of dataclasses, dicts, lists/tuples, tensors and scalars."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            yield from flatten(getattr(value, f.name), f"{prefix}{f.name}.")
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from flatten(item, f"{prefix}{key}.")
    else:
        yield prefix.rstrip("."), value


def same(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def backbones() -> list[tuple[str, Any]]:
    """Every registered family with its defaults, the options that change what it reads, and the test backbone."""
    out = [(name, lambda name=name: build(name)) for name in registry.families()]
    out.append(("hivt frame_heading=native", lambda: build("hivt", frame_heading="native")))
    out.append(("hivt history 50", lambda: build("hivt", history_steps=50, future_steps=60)))
    out.append(("qcnet32", lambda: build("qcnet32")))
    out.append(("hpnet32 parity=official", lambda: build("hpnet32", parity="official")))
    out.append(("forecast_mae32 parity=official", lambda: build("forecast_mae32", parity="official")))
    out.append(("qcnet32 parity=official", lambda: build("qcnet32", parity="official")))
    out.append(("tiny", lambda: TinyBackbone(history_steps=20, future_steps=30)))
    return out


@pytest.fixture(scope="module")
def scenarios(tmp_path_factory: pytest.TempPathFactory) -> list[Scenario]:
    root = tmp_path_factory.mktemp("no-leak")
    out = [read_av2(p, "train", ConvertConfig("argoverse2", track_filter="all"))[0]
           for p in write_av2(root / "av2" / "train", 2, 5, progress=False)]
    av1_config = ConvertConfig("argoverse1", track_filter="all", map_dir=str(root / "av1" / "maps"))
    av1 = write_av1(root / "av1", 2, 5, progress=False)
    av1_config = dataclasses.replace(av1_config, map_fingerprint=map_fingerprint(root / "av1" / "maps"))
    out += [read_av1(p, "train", av1_config)[0] for p in av1]
    write_womd(root / "womd" / "training", 2, 5, progress=False)
    out += [read_womd(item, "training", ConvertConfig("waymo", track_filter="all"))[0]
            for item in discover_womd(root / "womd" / "training")["training"]]
    zarr_path, map_path, _ = write_lyft(root / "lyft", 1, 5, progress=False)
    out.append(read_lyft(f"{zarr_path}#000000", "train", ConvertConfig("lyft", horizon=150, track_filter="all",
                                                                        map_path=str(map_path)))[0])
    write_interaction(root / "interaction", 2, 5, progress=False)
    interaction = ConvertConfig("interaction", track_filter="all")
    out += [read_interaction(item, "recorded", interaction)[0]
            for item in discover_interaction(root / "interaction")["recorded"]]
    real = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "real"
    for folder in sorted((real / "argoverse2" / "train").glob("*")) if real.is_dir() else []:
        out.append(read_av2(folder, "train", ConvertConfig("argoverse2", track_filter="all"))[0])
    record = real / "waymo" / "training" / "motion_data_one_scenario.tfrecord"
    if record.is_file():
        out += [read_womd(item, "training", ConvertConfig("waymo", track_filter="all"))[0]
                for item in discover_womd(record)["training"]]
    if (real / "interaction" / "maps").is_dir():
        out += [read_interaction(item, "recorded", interaction)[0]
                for item in discover_interaction(real / "interaction")["recorded"][20:22]]
    assert {s.dataset for s in out} == {"argoverse1", "argoverse2", "interaction", "lyft", "waymo"}
    return out


def test_without_future_is_a_valid_history_only_scenario(scenarios: list[Scenario]) -> None:
    for scenario in scenarios:
        cut = without_future(scenario)
        validate(cut)
        assert cut.num_native_steps == scenario.current_step + 1
        assert not cut.valid[:, scenario.current_step + 1:].any() and cut.valid.any(axis=1).all()


@pytest.mark.parametrize("name,make", backbones(), ids=[n for n, _ in backbones()])
def test_featurize_reads_nothing_after_the_current_step(name: str, make: Any, scenarios: list[Scenario]) -> None:
    torch.manual_seed(0)
    backbone = make()
    labels = set(backbone.label_fields)
    assert labels, f"{name} names no label fields"
    for scenario in scenarios:
        full = dict(flatten(backbone.featurize(scenario)))
        cut = dict(flatten(backbone.featurize(without_future(scenario))))
        assert full.keys() == cut.keys() and labels <= full.keys(), name
        changed = [key for key in full if key not in labels and not same(full[key], cut[key])]
        assert not changed, f"{name} on {scenario.dataset} {scenario.scenario_id}: {changed} depend on the future"
