"""The contract every registered backbone family keeps (train/backbones/base.py), on each family's CPU preset — its
smallest registered preset by parameter count — found through the registry, so a family registered tomorrow is
covered the day it registers:

- no future leak: featurizing a scenario whose steps after the current one are deleted (as a test split holds it)
  gives the same sample but for the family's `label_fields`, and so does the same history cut as a pre-training
  window; under both parity modes and the options that change what a model reads, on generated
  AV2/AV1/WOMD/Lyft/INTERACTION scenes and the real samples when present (comparing whole samples covers the
  agent set, its order, each agent's frame and every input at once); and no family module reads a scenario's
  steps but through the cut (agent_history.py, future_targets.py);
- SE(2) invariance (parity=project; the official networks' raw angles are not invariant, which is what
  parity=official reproduces): rotating and shifting the whole scene moves every agent frame with it and leaves
  the embeddings, the SSL embeddings and the agent-frame predictions as they were;
- purity: `encode`, `ssl_embedding`, `forward` and `loss` leave the batch as it was, and two calls agree;
- learning: a few steps of the family's own loss on two small scenes lower it markedly;
- the command line: pre-train → export-encoder → fine-tune → eval on tiny shards, with the family's recipes, its
  pre-training options and its own encoder loading.

Scenes are generated AV2 (AV1, WOMD) samples converted by the project's readers; the fast checks use them cut to
a few agents and the map around them. Family-specific checks stay in each family's tests.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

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
from smartpretrain.convert.interaction.layout import discover as discover_interaction
from smartpretrain.convert.interaction.read import read_scenario as read_interaction
from smartpretrain.convert.interaction.write import write_recordings as write_interaction
from smartpretrain.convert.lyft.read import read_scenario as read_lyft
from smartpretrain.convert.lyft.write import write_sample as write_lyft
from smartpretrain.convert.waymo.discover import discover as discover_womd
from smartpretrain.convert.waymo.read import read_scenario as read_womd
from smartpretrain.convert.waymo.write import write_sample as write_womd
from smartpretrain.schema import SCHEMA_VERSION, Scenario, encode, validate
from smartpretrain.schema.setio import SetWriter, sample_key
from smartpretrain.train import backbones as backbones_package
from smartpretrain.train.backbones import Backbone, build, registry
from smartpretrain.train.backbones.parity import PARITY_MODES
from smartpretrain.train.cli import app
from smartpretrain.train.data.views import window
from smartpretrain.train.runtime.run_folder import load_checkpoint
from smartpretrain.train.tasks.export import read_encoder
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner

FAMILIES = registry.families()
# Options of a family that change what its featurize reads (the no-leak check runs them too).
READING_OPTIONS: dict[str, list[dict[str, Any]]] = {
    "hivt": [{"frame_heading": "native"}, {"history_steps": 50, "future_steps": 60}],
}
_STEP_ARRAYS = ("position", "heading", "velocity", "size", "valid", "heading_valid", "velocity_valid")
_AGENT_ARRAYS = ("agent_type", "category", "is_ego", "is_focal", "is_interest", "difficulty")
_POLYLINE_ARRAYS = ("polyline_type", "polyline_source_id", "lane_type", "mark_type", "road_edge_type",
                    "is_intersection", "turn_direction", "has_traffic_control", "speed_limit_mps")


@functools.cache
def cpu_preset(family: str) -> str:
    """The family's smallest preset (fewest parameters): the one the contract runs."""
    def size(name: str) -> int:
        torch.manual_seed(0)
        return sum(p.numel() for p in build(name).parameters())

    return min((p for p in registry.presets() if registry.family_of(p) == family), key=lambda p: (size(p), p))


def cpu_backbone(family: str, parity: str | None = None, **options: Any) -> Backbone:
    """The family's CPU preset, seeded; `parity` None: the family's default (a family without the switch has only
    that one)."""
    preset = cpu_preset(family)  # before seeding: the first call builds every preset of the family
    torch.manual_seed(0)
    if parity not in (None, "project"):
        try:
            return build(preset, parity=parity, **options)
        except TypeError as error:
            if "parity" in str(error):
                pytest.skip(f"{family} has no parity option")
            raise
    return build(preset, **options)


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    """Tensors of a few agents: a second intra-op thread costs more than it gives, most of all on a busy machine
    (several times slower on 2 shared cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# --- scenes ----------------------------------------------------------------------------------------------------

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


def cropped(scenario: Scenario, keep_m: float, max_agents: int) -> Scenario:
    """A small scene: the agents observed at the current step within `keep_m` of the focal agent (at most
    `max_agents`, the focal one first kept) and the polylines with a point within 2·`keep_m` of it, their edges
    and signals renumbered."""
    c = scenario.current_step
    now = scenario.position[:, c, :2].astype(np.float64)
    centre = now[int(np.flatnonzero(scenario.is_focal & scenario.valid[:, c])[0])]
    seen = np.flatnonzero(scenario.valid[:, c] & (np.linalg.norm(now - centre, axis=1) < keep_m))
    rows = seen[np.argsort(~scenario.is_focal[seen], kind="stable")][:max_agents]
    rows.sort()
    offsets = scenario.polyline_offsets.astype(np.int64)
    near = np.linalg.norm(scenario.map_points[:, :2] - centre, axis=1) < 2 * keep_m
    keep = np.array([near[a:b].any() for a, b in zip(offsets[:-1], offsets[1:])], dtype=bool)
    new_index = np.cumsum(keep) - 1
    points = [scenario.map_points[a:b] for a, b, k in zip(offsets[:-1], offsets[1:], keep) if k]
    lengths = np.array([len(p) for p in points], dtype=np.int32)
    edges = keep[scenario.edge_index].all(axis=1)
    external = keep[scenario.external_edge_src]
    signals = keep[scenario.signal_lane]
    return scenario.replace(
        track_id=[scenario.track_id[i] for i in rows],
        **{name: getattr(scenario, name)[rows] for name in _STEP_ARRAYS + _AGENT_ARRAYS},
        map_points=np.concatenate(points) if points else scenario.map_points[:0],
        polyline_offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32),
        **{name: getattr(scenario, name)[keep] for name in _POLYLINE_ARRAYS},
        edge_index=new_index[scenario.edge_index[edges]].astype(np.int32), edge_type=scenario.edge_type[edges],
        external_edge_src=new_index[scenario.external_edge_src[external]].astype(np.int32),
        external_edge_type=scenario.external_edge_type[external],
        external_edge_target_id=scenario.external_edge_target_id[external],
        signal_lane=new_index[scenario.signal_lane[signals]].astype(np.int32),
        signal_stop_point=scenario.signal_stop_point[signals], signal_state=scenario.signal_state[:, signals])


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> list[Scenario]:
    """Generated scenes of each dataset (two; Lyft one), whole, and the real samples when they are present."""
    root = tmp_path_factory.mktemp("contract")
    out = [read_av2(p, "train", ConvertConfig("argoverse2", track_filter="all"))[0]
           for p in write_av2(root / "av2" / "train", 2, 5, progress=False)]
    av1 = write_av1(root / "av1", 2, 5, progress=False)
    av1_config = ConvertConfig("argoverse1", track_filter="all", map_dir=str(root / "av1" / "maps"),
                               map_fingerprint=map_fingerprint(root / "av1" / "maps"))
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


@pytest.fixture(scope="module")
def small(datasets: list[Scenario]) -> list[Scenario]:
    """The two generated AV2 scenes, each cut to 5 agents within 20 m of its focal agent and the map around."""
    out = [cropped(s, 20.0, 5) for s in datasets if s.dataset == "argoverse2"][:2]
    for scene in out:
        validate(scene)
    return out


# --- helpers ---------------------------------------------------------------------------------------------------

def flatten(value: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(path, leaf) pairs of a sample or batch made of dataclasses, dicts, lists/tuples, tensors and scalars."""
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


def tensors_of(value: Any) -> dict[str, torch.Tensor]:
    return {key: leaf.clone() for key, leaf in flatten(value) if isinstance(leaf, torch.Tensor)}


def family_and_parity() -> list[tuple[str, str]]:
    return [(family, parity) for family in FAMILIES for parity in PARITY_MODES]


# --- no future leak --------------------------------------------------------------------------------------------

def leak_cases() -> list[tuple[str, Any]]:
    """Every family's CPU preset in each parity mode, the options that change what a family reads, and the test
    backbone of tests/train/tiny_backbone.py."""
    cases = [(f"{family} parity={parity}", lambda family=family, parity=parity: cpu_backbone(family, parity))
             for family, parity in family_and_parity()]
    cases += [(f"{family} {options}", lambda family=family, options=options: cpu_backbone(family, **options))
              for family, variants in READING_OPTIONS.items() if family in FAMILIES for options in variants]
    cases.append(("tiny", lambda: TinyBackbone(history_steps=20, future_steps=30)))
    return cases


def per_step_reads(source: str) -> list[str]:
    """`name.field` for every read of a per-step array (position, valid, ...) off a parameter typed `Scenario`."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            scenarios = {a.arg for a in node.args.args + node.args.kwonlyargs
                         if isinstance(a.annotation, ast.Name) and a.annotation.id == "Scenario"}
            found += [f"{n.value.id}.{n.attr} (line {n.lineno})" for n in ast.walk(node)
                      if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in scenarios
                      and n.attr in _STEP_ARRAYS]
    return found


def test_only_the_cut_reads_a_scenarios_steps() -> None:
    """The families read a scenario's per-step arrays through agent_history.py (steps <= the current one) and
    future_targets.py (the labels) only, so that a featurize cannot pick a later step by mistake."""
    root = Path(backbones_package.__path__[0])
    assert per_step_reads((root / "agent_history.py").read_text()) and per_step_reads(
        (root / "future_targets.py").read_text())  # the check sees reads where they are
    readers = {str(path.relative_to(root)): reads for path in sorted(root.rglob("*.py"))
               if path.name not in ("agent_history.py", "future_targets.py")
               and (reads := per_step_reads(path.read_text()))}
    assert not readers, readers


def test_without_future_is_a_valid_history_only_scenario(datasets: list[Scenario]) -> None:
    for scenario in datasets:
        cut = without_future(scenario)
        validate(cut)
        assert cut.num_native_steps == scenario.current_step + 1
        assert not cut.valid[:, scenario.current_step + 1:].any() and cut.valid.any(axis=1).all()


@pytest.mark.parametrize("name,make", leak_cases(), ids=[name for name, _ in leak_cases()])
def test_featurize_reads_nothing_after_the_current_step(name: str, make: Any, datasets: list[Scenario]) -> None:
    backbone = make()
    labels = set(backbone.label_fields)
    assert labels, f"{name} names no label fields"
    labelled = False
    for scenario in datasets:
        full = backbone.featurize(scenario)
        views = {"future deleted": without_future(scenario)}
        start = scenario.current_step - backbone.history_steps + 1
        if start >= 0:  # the same history steps, re-based as a pre-training window (current step H - 1)
            views["window"] = window(scenario, start, backbone.history_steps)
        flat = dict(flatten(full))
        assert labels <= flat.keys(), name
        for view, cut in views.items():
            other = dict(flatten(backbone.featurize(cut)))
            assert flat.keys() == other.keys(), (name, view)
            changed = [key for key in flat if key not in labels and not same(flat[key], other[key])]
            assert not changed, f"{name}, {view}, {scenario.dataset} {scenario.scenario_id}: {changed} depend on " \
                                f"the future"
        if "window" in views:
            assert not bool(backbone.has_labels(backbone.collate([backbone.featurize(views["window"])])).any())
        labelled |= bool(backbone.has_labels(backbone.collate([full])).any())
    assert labelled, f"{name}: no downstream sample has a label"


# --- SE(2) invariance ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("family", FAMILIES)
def test_rotating_and_shifting_the_scene_moves_the_frames_and_nothing_else(family: str,
                                                                           small: list[Scenario]) -> None:
    net = cpu_backbone(family).eval()
    angle, shift = 2.3, (37.0, -12.5)
    scene = small[0]
    base = net.collate([net.featurize(scene)])
    moved = net.collate([net.featurize(transformed(scene, angle, shift))])
    index, moved_index = net.agent_index(base), net.agent_index(moved)
    assert index.track_id == moved_index.track_id and torch.equal(index.scene, moved_index.scene)
    rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
    expected = index.origin.double() @ rot.T + torch.tensor(shift, dtype=torch.float64)
    torch.testing.assert_close(moved_index.origin.double(), expected, atol=1e-3, rtol=0)
    turn = (moved_index.heading.double() - index.heading.double() - angle + math.pi) % (2 * math.pi) - math.pi
    assert turn.abs().max() < 1e-4
    with torch.no_grad():
        pairs = {"encode": (net.encode(base), net.encode(moved)),
                 "ssl_embedding": (net.ssl_embedding(base), net.ssl_embedding(moved))}
        a, b = net(base), net(moved)
    for name, (x, y) in pairs.items():
        torch.testing.assert_close(x, y, atol=1e-3, rtol=0, msg=lambda m, name=name: f"{family} {name}: {m}")
    # predictions of the agents observed at the current step (the others are predicted by no benchmark)
    now = torch.tensor([bool(scene.valid[scene.track_id.index(t), scene.current_step]) for t in index.track_id])
    assert now.sum() >= 2
    for name in ("trajectories", "logits", "scale"):
        x, y = getattr(a, name), getattr(b, name)
        if x is not None:
            torch.testing.assert_close(x[now], y[now], atol=1e-3, rtol=0,
                                       msg=lambda m, name=name: f"{family} {name}: {m}")


# --- purity ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("family,parity", family_and_parity())
def test_encode_forward_and_loss_leave_the_batch_as_it_was(family: str, parity: str, small: list[Scenario]) -> None:
    net = cpu_backbone(family, parity).eval()
    batch = net.collate([net.featurize(s) for s in small])
    before = tensors_of(batch)
    rows = len(net.agent_index(batch).track_id)
    with torch.no_grad():
        first, ssl_first = net.encode(batch), net.ssl_embedding(batch)
        prediction = net(batch)
        loss = net.loss(batch, prediction)
        second, ssl_second = net.encode(batch), net.ssl_embedding(batch)
        again = net(batch)
    assert first.shape == (rows, net.embed_dim) and ssl_first.shape == (rows, net.ssl_embed_dim)
    assert torch.isfinite(loss) and torch.isfinite(first).all()
    assert torch.equal(first, second) and torch.equal(ssl_first, ssl_second)
    assert torch.equal(prediction.trajectories, again.trajectories) and torch.equal(prediction.logits, again.logits)
    after = tensors_of(batch)
    assert after.keys() == before.keys()
    changed = [name for name, value in before.items() if not torch.equal(after[name], value)]
    assert not changed, f"{family} changed its batch: {changed}"


# --- learning --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("family", FAMILIES)
def test_a_few_steps_of_its_own_loss_lower_it(family: str, small: list[Scenario]) -> None:
    # eval mode: no dropout, so that the loss before and after is the same function of the weights
    net = cpu_backbone(family).eval()
    batch = net.collate([net.featurize(s) for s in small])
    assert bool(net.has_labels(batch).any())
    optimizer = torch.optim.AdamW(net.parameters(), lr=2e-2)
    losses = []
    for _ in range(12):
        loss = net.loss(batch, net(batch))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    with torch.no_grad():
        end = net.loss(batch, net(batch)).item()
    print(f"{family}: loss {losses[0]:.3f} -> {end:.3f}")
    assert losses[0] - end > 0.2 * abs(losses[0]), losses + [end]


# --- the command line ------------------------------------------------------------------------------------------

def write_shards(folder: Path, scenes: list[Scenario], split: str) -> str:
    """`scenes` as a shard set of the split (the writer `sp-shards filter` uses, per-member digests)."""
    writer = SetWriter(folder, 2)
    for scene in scenes:
        scene = scene.replace(split=split)
        writer.add(sample_key(scene.dataset, split, scene.scenario_id), encode(scene))
    writer.finish({"format": "smartpretrain.shards", "schema_version": SCHEMA_VERSION, "codec": "blosc2-zstd",
                   "dataset": scenes[0].dataset, "split": split, "converter": {"track_filter": "all"}})
    return str(folder)


@pytest.fixture(scope="module")
def shard_sets(tmp_path_factory: pytest.TempPathFactory, datasets: list[Scenario]) -> dict[str, str]:
    """Tiny AV2 shards of small scenes: two to train on, two to evaluate."""
    root = tmp_path_factory.mktemp("contract-cli")
    av2 = [s for s in datasets if s.dataset == "argoverse2"]
    scenes = [cropped(s, keep, 5) for keep in (20.0, 15.0) for s in av2[:2]]
    scenes = [s.replace(scenario_id=f"{s.scenario_id}-{k}") for k, s in enumerate(scenes)]
    return {"train": write_shards(root / "train", scenes[:2], "train"),
            "val": write_shards(root / "val", scenes[2:], "val")}


def invoke(*args: object) -> str:
    result = CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result.output


def shapes(state: dict[str, torch.Tensor], prefix: str = "") -> dict[str, tuple[int, ...]]:
    return {k.removeprefix(prefix): tuple(v.shape) for k, v in state.items() if k.startswith(prefix)}


@pytest.mark.parametrize("family", FAMILIES)
def test_pretrain_export_finetune_eval(family: str, shard_sets: dict[str, str], tmp_path: Path) -> None:
    preset = cpu_preset(family)
    fast = ["--workers", "0", "--device", "cpu", "--no-progress", "--batch-size", "2"]
    invoke("pretrain", "--shards", shard_sets["train"], "--out", tmp_path / "pre", "--model", preset,
           "--max-steps", "1", *fast)
    assert json.loads((tmp_path / "pre" / "summary.json").read_text())["steps"] == 1
    stored = json.loads((tmp_path / "pre" / "config.json").read_text())
    recipe = registry.recipe(preset, "pretrain")
    assert (stored["model"], stored["epochs"], stored["lr"], stored["weight_decay"]) == (
        preset, recipe.epochs, recipe.lr, recipe.weight_decay)
    checkpoint = load_checkpoint(tmp_path / "pre")["model"]
    pretrained = build(preset, **registry.pretrain_options(preset), history_steps=stored["history_steps"])
    assert shapes(checkpoint, "backbone.") == shapes(pretrained.state_dict())  # the family's pre-training options

    encoder = tmp_path / "encoder.pt"
    invoke("export-encoder", tmp_path / "pre", "--out", encoder)
    payload = read_encoder(encoder)
    assert payload["model"] == preset and not set(registry.pretrain_options(preset)) & set(payload["model_options"])
    assert payload["state_dict"].keys() == pretrained.encoder_state_dict().keys()
    prefix = "backbone." if payload["branch"] == "online" else "momentum_backbone."
    for key, value in payload["state_dict"].items():
        assert torch.equal(value, checkpoint[prefix + key]), key

    output = invoke("finetune", "--init", encoder, "--shards", shard_sets["train"], "--out", tmp_path / "ft",
                    "--max-steps", "1", "--lr", "0", *fast)
    assert "tensors loaded" in output and json.loads((tmp_path / "ft" / "summary.json").read_text())["steps"] == 1
    tuned_config = json.loads((tmp_path / "ft" / "config.json").read_text())
    report = tuned_config["init_report"]
    assert report["loaded"] and report["unexpected"] == []
    assert tuned_config["epochs"] == registry.recipe(preset, "finetune").epochs
    # lr 0: the fine-tuned encoder's weights are what the family's own loader makes of the exported ones (its
    # buffers, e.g. BatchNorm statistics, follow the fine-tuning batches)
    reference = build(preset, history_steps=tuned_config["history_steps"], future_steps=tuned_config["future_steps"],
                      **tuned_config["model_options"])
    reference.load_encoder_state_dict(payload["state_dict"])
    tuned = load_checkpoint(tmp_path / "ft")["model"]
    assert shapes(tuned) == shapes(reference.state_dict())
    weights = dict(reference.named_parameters())
    encoder = [key for key in reference.encoder_state_dict() if key in weights]
    assert encoder
    for key in encoder:
        assert torch.equal(tuned[key], weights[key]), key

    metrics = tmp_path / "metrics.json"
    assert "minADE" in invoke("eval", tmp_path / "ft", "--shards", shard_sets["val"], "--out", metrics,
                              "--no-progress", "--batch-size", "2")
    result = json.loads(metrics.read_text())[str(tmp_path / "ft")][shard_sets["val"]]
    assert result["agents"] == 2  # AV2's benchmark: the focal track of each scenario
    scores = {name: value for name, value in result.items() if name.startswith(("minADE@", "minFDE@", "MR@"))}
    assert "minFDE@1" in scores and len(scores) >= 4 and all(math.isfinite(v) for v in scores.values()), result
