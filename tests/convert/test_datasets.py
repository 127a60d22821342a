"""The dataset registry: the built-in plug-ins are found in their folders and through their entry points, each can be
read and sampled, the commands and the recipe come from the plug-ins, and `sp-convert sample DATASET` is one
command dispatched through the registry (default split per dataset, unknown names refused)."""

from __future__ import annotations

import json
from importlib.metadata import entry_points
from pathlib import Path

import pytest
from smartpretrain.convert.config import ConvertConfig, config_differences
from smartpretrain.convert.datasets import DATASETS, ENTRY_POINT_GROUP, PluginError, get_dataset
from smartpretrain.convert.plugin import DatasetOption, DatasetPlugin, LazyFunction
from typer.main import get_command

BUILT_IN = ("argoverse1", "argoverse2", "interaction", "waymo")
LEGACY_RECIPES = ("argoverse1", "argoverse2", "waymo")  # the datasets that were built in before the plug-ins


def test_the_built_ins_are_listed_as_entry_points_and_found_in_their_folders() -> None:
    declared = {e.name: e.value for e in entry_points(group=ENTRY_POINT_GROUP)}
    assert {name: declared.get(name) for name in BUILT_IN} == {
        name: f"smartpretrain.convert.{name}:DATASET" for name in BUILT_IN}
    assert set(BUILT_IN) <= set(DATASETS.names())
    for name in BUILT_IN:
        assert DATASETS.origin(name) == f"built-in smartpretrain.convert.{name}"


@pytest.mark.parametrize("dataset", BUILT_IN)
def test_every_dataset_has_a_reader_and_a_sample_writer(dataset: str) -> None:
    plugin = get_dataset(dataset)
    assert plugin.name == dataset and callable(plugin.discover) and callable(plugin.read)
    assert callable(plugin.write_sample) and plugin.sample_splits is not None
    assert plugin.sample_splits.default != plugin.sample_splits.history_only
    assert isinstance(plugin.read, LazyFunction) and callable(plugin.read.resolve())  # the target exists


def test_listing_the_datasets_imports_no_parser() -> None:
    """The plug-ins are imported to build the commands: their heavy readers must wait for a conversion."""
    import subprocess
    import sys

    code = ("import sys; from smartpretrain.convert.datasets import DATASETS; DATASETS.names(); "
            "print(sorted(m for m in ('pyarrow', 'polars', 'google.protobuf', 'pandas', 'av2') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout


def test_the_recipe_of_the_built_ins_keeps_its_layout() -> None:
    """Manifests written before the plug-ins hold these keys in this order for every dataset; the config hash
    over them decides whether an existing folder resumes (config.py, LEGACY_RECIPE)."""
    keys = ["dataset", "map_spacing_m", "map_tolerance_m", "horizon", "track_filter", "shard_size", "codec",
            "map_radius_m", "map_fingerprint", "converter_version", "schema_version"]
    for dataset in LEGACY_RECIPES:
        assert list(ConvertConfig(dataset).as_dict()) == keys
    assert list(ConvertConfig("interaction").as_dict()) == [*keys[:7], "history_steps", "future_steps",
                                                          "stride_steps", *keys[9:]]
    assert ConvertConfig("argoverse2").as_dict()["map_radius_m"] is None
    assert ConvertConfig("waymo").as_dict()["map_fingerprint"] == ""
    # The hash of today's AV2 default recipe, written out: a change here would refuse every existing AV2 folder.
    recipe = {"dataset": "argoverse2", "map_spacing_m": 1.0, "map_tolerance_m": 0.05, "horizon": 110,
              "track_filter": "complete", "shard_size": 256, "codec": "blosc2-zstd", "map_radius_m": None,
              "map_fingerprint": "", "converter_version": "0.2.0", "schema_version": "1.3.0"}
    import hashlib

    expected = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]
    assert ConvertConfig("argoverse2").digest() == expected


def test_av1_options_are_checked_defaulted_and_derived(tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "pruned_argoverse_MIA_10316_vector_map.xml").write_text("<ArgoverseVectorMap></ArgoverseVectorMap>")
    config = ConvertConfig("argoverse1", map_dir=maps)
    assert config.option("map_dir") == str(maps) and config.option("map_radius_m") == 100.0
    from smartpretrain.convert.argoverse1.city_map import map_fingerprint

    assert config.as_dict()["map_fingerprint"] == map_fingerprint(maps) != ""
    assert "map_dir" not in config.as_dict()  # a path: not part of the recipe
    with pytest.raises(TypeError, match="dataset argoverse2 has no option map_dir"):
        ConvertConfig("argoverse2", map_dir=maps)
    with pytest.raises(ValueError, match="--map-radius must be a finite float"):
        ConvertConfig("argoverse1", map_radius_m=float("inf"))
    other = ConvertConfig("argoverse1", map_dir=maps, map_radius_m=50)
    assert config_differences(config.as_dict(), other) == ["--map-radius 100.0 (in the folder) vs 50.0 (now)"]


@pytest.mark.parametrize("bad", [
    dict(name="Bad Name"), dict(name="sample"),
    dict(options=(DatasetOption("x", float, "a"), DatasetOption("x", float, "b"))),
    dict(sample_splits=None, write_sample=lambda *a: ""),
    dict(discover_options=("stride",)),  # names no option of the plug-in
])
def test_a_malformed_plugin_is_refused_when_declared(bad: dict) -> None:
    fields = dict(name="ok", summary="s", src_help="h", source=get_dataset("argoverse2").source,
                  discover=lambda src, split: {}, read=lambda *a: None, inputs=lambda item: [])
    with pytest.raises(ValueError):
        DatasetPlugin(**{**fields, **bad})


def test_discovery_gets_the_options_the_plugin_declares_for_it() -> None:
    """A plug-in whose items depend on its options (INTERACTION: how recordings are cut into cases) names them in
    `discover_options`; `find_items` passes their values from the config, and nothing to a plug-in that names none."""
    from types import SimpleNamespace

    seen: list[tuple] = []

    def discover(src, split, **options):
        seen.append((src, split, options))
        return {"train": []}

    fields = dict(summary="s", src_help="h", source=get_dataset("argoverse2").source, discover=discover,
                  read=lambda *a: None, inputs=lambda item: [],
                  options=(DatasetOption("stride", int, "frames", default=20), DatasetOption("other", int, "o")))
    config = SimpleNamespace(option={"stride": 7, "other": 1}.__getitem__)
    DatasetPlugin(name="strided", discover_options=("stride",), **fields).find_items(Path("x"), "val", config)
    DatasetPlugin(name="plain", **fields).find_items(Path("y"), None, config)
    assert seen == [(Path("x"), "val", {"stride": 7}), (Path("y"), None, {})]


def test_every_registered_dataset_is_a_command_with_its_own_options() -> None:
    from smartpretrain.convert.cli import app

    commands = get_command(app).commands
    assert set(DATASETS.names()) | {"sample"} == set(commands)
    flags = {name: {opt for p in commands[name].params for opt in p.opts} for name in DATASETS.names()}
    assert {"--map-dir", "--map-radius"} <= flags["argoverse1"]
    assert not {"--map-dir", "--map-radius"} & (flags["argoverse2"] | flags["waymo"])
    assert "--map-fingerprint" not in flags["argoverse1"]  # derived, not a command-line option
    for name in DATASETS.names():
        assert {"--out", "--horizon", "--tracks", "--map-spacing", "--workers", "--part", "--codec"} <= flags[name]


@pytest.mark.parametrize("dataset", BUILT_IN)
def test_sample_writes_the_default_split_and_converts(dataset: str, tmp_path: Path, sp_convert) -> None:
    native = tmp_path / "native"
    result = sp_convert("sample", dataset, "--out", native, "--scenarios", 1, "--seed", 2, "-q")
    assert result.exit_code == 0, result.output
    default = get_dataset(dataset).sample_splits.default
    assert result.output.startswith("wrote 1 ") and f"{native / default}" in result.output
    extra = ["--map-dir", native / "maps"] if dataset == "argoverse1" else []
    source = native / default if dataset == "argoverse1" else native
    result = sp_convert(dataset, source, *extra, "--out", tmp_path / "shards", "-q")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "shards" / dataset / default / "manifest.json").is_file()


def test_an_unknown_dataset_is_refused_naming_the_known_ones(tmp_path: Path, sp_convert) -> None:
    result = sp_convert("sample", "nuscenes", "--out", tmp_path)
    assert result.exit_code == 2
    assert all(name in result.output for name in BUILT_IN), result.output
    with pytest.raises(PluginError, match="known: argoverse1, argoverse2, interaction, lyft, waymo"):
        get_dataset("nuscenes")
    with pytest.raises(ValueError, match="unknown dataset 'nuscenes'"):
        ConvertConfig("nuscenes")
