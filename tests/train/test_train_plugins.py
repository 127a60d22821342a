"""Backbone families and objectives are plug-ins: the built-ins are listed by their entry points, and a family and an
objective from a separately installed distribution (a dist-info with entry_points.txt on the path, as `pip install`
leaves it) pre-train through `sp-train` like the built-ins, their options in its help, its config and its error
messages; the registries refuse what would silently change a command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest
from smartpretrain.schema.plugins import PluginError, PluginRegistry
from smartpretrain.train.backbones import registry
from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.runtime.objective_plugin import ObjectivePlugin, UnsupportedBackbone
from smartpretrain.train.runtime.objectives import OBJECTIVES, ObjectiveRegistry
from smartpretrain.train.runtime.options import Option
from tiny_backbone import TinyBackbone

TESTS_TRAIN = Path(__file__).resolve().parent

BUILTIN_FAMILIES = {"forecast_mae", "hivt", "hpnet", "qcnet"}
BUILTIN_OBJECTIVES = {"mae", "smartpretrain"}


def test_entry_points_list_the_builtin_families_and_objectives() -> None:
    families = {e.name: e for e in entry_points(group="smartpretrain.backbones")}
    objectives = {e.name: e for e in entry_points(group="smartpretrain.objectives")}
    assert BUILTIN_FAMILIES <= set(families) and BUILTIN_OBJECTIVES <= set(objectives)
    for name in BUILTIN_FAMILIES:  # each entry point is the object its folder exports (one plug-in, not two)
        assert families[name].load() is registry.FAMILIES.get(name)
    for name in BUILTIN_OBJECTIVES:
        assert objectives[name].load() is OBJECTIVES.get(name)
    assert set(registry.families()) >= BUILTIN_FAMILIES


PLUGIN = '''
from collections.abc import Mapping

from smartpretrain.train.backbones.family import BackboneFamily
from smartpretrain.train.backbones.recipe import Recipe
from smartpretrain.train.runtime.objective_plugin import EncoderExport, ObjectivePlugin
from smartpretrain.train.runtime.options import Option
from tiny_backbone import TinyBackbone


class ExtNet(TinyBackbone):
    """A family from outside the repository."""


FAMILY = BackboneFamily("extnet", ExtNet, {"extnet10": {"history_steps": 10, "embed_dim": 16}},
                        pretrain=Recipe(epochs=1, lr=1e-3, weight_decay=0.0, source="the plug-in's"))


def build_module(backbone, options: Mapping):
    return backbone


def build_loop(module, options: Mapping, seed: int):
    from smartpretrain.train.tasks.finetune import FinetuneObjective

    class Scaled(FinetuneObjective):
        def losses(self, model, batch):
            out = super().losses(model, batch)
            return {**out, "loss": out["loss"] * options["ext_scale"]}

    return Scaled(module)


def export(module, options: Mapping, branch: str, step: int, total_steps: int):
    return EncoderExport(module.encoder_state_dict(), "online", 0.0, f"extobj encoder of step {step}")


OBJECTIVE = ObjectivePlugin(
    name="extobj", help="supervised pre-training with a scaled loss (a test plug-in)",
    build_module=build_module, build_loop=build_loop, export=export, needs_future=True,
    options=(Option("ext_scale", "Factor on the backbone's own loss.", float, 1.0),))
'''


def install_plugin(site: Path) -> dict[str, str]:
    """The plug-in package and its dist-info in `site`; the environment that puts both on the path."""
    (site / "extplugin").mkdir(parents=True)
    (site / "extplugin" / "__init__.py").write_text(PLUGIN)
    info = site / "extplugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: extplugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[smartpretrain.backbones]\nextnet = extplugin:FAMILY\n\n"
                                           "[smartpretrain.objectives]\nextobj = extplugin:OBJECTIVE\n")
    path = os.pathsep.join([str(site), str(TESTS_TRAIN), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "COLUMNS": "200"}


def sp_train(env: dict[str, str], *args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "smartpretrain.train.cli", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=600)


def test_an_installed_family_and_objective_pretrain_through_sp_train(run_shards: Path, tmp_path: Path) -> None:
    env = install_plugin(tmp_path / "site")
    help_text = " ".join(sp_train(env, "pretrain", "--help").stdout.split())
    assert "extobj: supervised pre-training with a scaled loss" in help_text
    assert "Objective extobj:" in help_text and "--ext-scale" in help_text
    run = tmp_path / "run"
    done = sp_train(env, "pretrain", "--shards", run_shards, "--out", run, "--model", "extnet10", "--objective",
                    "extobj", "--ext-scale", "2.5", "--max-steps", "2", "--batch-size", "2", "--workers", "0",
                    "--device", "cpu", "--log-every", "1", "--no-progress", "--no-tensorboard")
    assert done.returncode == 0, done.stderr
    stored = json.loads((run / "config.json").read_text())
    assert stored["objective"] == "extobj" and stored["ext_scale"] == 2.5 and stored["model"] == "extnet10"
    assert "tau" not in stored  # another objective's options are not this run's
    assert stored["model_options"]["future_steps"] == 60  # needs_future: the AV2 data's 60 future steps
    assert stored["epochs"] == 1 and stored["lr"] == 1e-3  # the plug-in family's recipe
    assert json.loads((run / "summary.json").read_text())["steps"] == 2
    exported = sp_train(env, "export-encoder", run, "--out", tmp_path / "encoder.pt")
    assert exported.returncode == 0 and "extobj encoder of step 2" in exported.stdout, exported.stderr
    wrong = sp_train(env, "pretrain", "--shards", run_shards, "--out", tmp_path / "x", "--objective", "nope")
    assert wrong.returncode == 2 and "extobj" in wrong.stderr and "smartpretrain" in wrong.stderr


def test_a_plugin_that_fails_to_load_is_one_line_naming_it(tmp_path: Path) -> None:
    env = install_plugin(tmp_path / "site")
    (tmp_path / "site" / "extplugin" / "__init__.py").write_text("raise ImportError('needs libfoo')\n")
    done = sp_train(env, "pretrain", "--shards", "x")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "extplugin:OBJECTIVE of extplugin 1.0 failed to load: ImportError: needs libfoo" in done.stderr


def test_the_objective_folder_walk_imports_only_objective_packages(tmp_path: Path) -> None:
    """train/ has torch-heavy sub-packages: the walk reads each __init__.py and imports only those defining
    OBJECTIVE (a package that merely mentions the name is not one)."""
    package = tmp_path / "objs_pkg"
    for name, text in {"": "", "one": "from objs_pkg.one.plugin import OBJECTIVE\n", "two": "OBJECTIVE = None\n",
                       "heavy": "raise ImportError('would import torch')\n# OBJECTIVE\n"}.items():
        (package / name).mkdir(parents=True, exist_ok=True)
        (package / name / "__init__.py").write_text(text)
    found = ObjectiveRegistry("objective", "sp.test.none", "objs_pkg", "OBJECTIVE", ObjectivePlugin)
    sys.path.insert(0, str(tmp_path))
    try:
        assert found._builtin_modules() == ["objs_pkg.one", "objs_pkg.two"]
    finally:
        sys.path.remove(str(tmp_path))


def test_sp_train_help_lists_objectives_without_importing_torch() -> None:
    code = ("import sys; from smartpretrain.train.cli import app; "
            "from smartpretrain.train.runtime.objectives import OBJECTIVES; "
            "print(sorted(OBJECTIVES.names()), 'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.stdout.split("]")[-1].strip() == "False", done.stdout + done.stderr
    assert "'mae', 'smartpretrain'" in done.stdout


def test_the_backbone_registry_refuses_what_would_change_a_command(monkeypatch: pytest.MonkeyPatch) -> None:
    fresh = PluginRegistry("backbone family", "smartpretrain.backbones", "smartpretrain.train.backbones", "FAMILY",
                           BackboneFamily)
    monkeypatch.setattr(registry, "FAMILIES", fresh)  # the shared registry stays as other tests expect it
    registry.register("dup-a", TinyBackbone, {"dup-a10": {"history_steps": 10}})
    registry.register("dup-a", TinyBackbone, {"dup-a10": {"history_steps": 10}})  # the same again: no-op
    with pytest.raises(KeyError, match="unknown model 'nope'"):
        registry.family("nope")
    assert registry.family_of("dup-a10") == "dup-a" and registry.build("dup-a10").history_steps == 10
    assert registry.build("dup-a", history_steps=12).history_steps == 12  # a family name: the factory's defaults
    with pytest.raises(PluginError, match="two backbone family plug-ins are named 'dup-a'"):
        registry.register("dup-a", TinyBackbone, {"dup-a12": {"history_steps": 12}})
    registry.register("dup-b", TinyBackbone, {"dup-a10": {"history_steps": 10}})
    with pytest.raises(PluginError, match="preset 'dup-a10' is declared by two backbone families: dup-a"):
        registry.build("dup-a10")


def test_an_objective_refuses_a_backbone_it_cannot_train() -> None:
    mae = OBJECTIVES.get("mae")
    with pytest.raises(UnsupportedBackbone, match=r"--objective mae trains MaskedTokenBackbone backbones only, "
                                                  r"and tiny10 \(TinyBackbone\) is not one; .* pre-train tiny10"):
        mae.check_backbone(TinyBackbone, "tiny10")
    OBJECTIVES.get("smartpretrain").check_backbone(TinyBackbone, "tiny10")  # any Backbone


def test_plugin_types_are_checked() -> None:
    things = PluginRegistry("backbone family", "sp.test.none", "smartpretrain.train.backbones", "FAMILY",
                            BackboneFamily)
    with pytest.raises(PluginError, match="is a str, not a BackboneFamily"):
        things.register("hivt")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="declares x more than once"):
        ObjectivePlugin("o", "", build_module=print, build_loop=print, export=print,  # type: ignore[arg-type]
                        options=(Option("x", ""), Option("x", "")))
