"""Lyft Level 5 Motion Prediction: scene zarrs (`scenes/<split>.zarr`) + the city's semantic map
(`semantic_map.pb`, a road_network `MapFragment`) + `meta.json` (the world frame's place on Earth).

`zarr_source` finds the scenes and reads one (zarr-python 2); `agents` says which rows are agents, their types
and which the prediction challenge scored; `road_network`, `geo`, `centerline`, `semantic_map` and `map_cache`
read the map into the world frame once per process, `map_crop` and `signals` cut it around a scenario; `read`
assembles the Scenario; `write` writes simulated scenes in the same native layout. `DATASET` is the plug-in
sp-convert finds, with Lyft's own options: the map, meta.json, the crop radius and the cut.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

from smartpretrain.convert.inputs import InputRef
from smartpretrain.convert.lyft.zarr_source import discover, item_inputs
from smartpretrain.convert.plugin import (
    CC_BY_NC_SA_4_0,
    DatasetOption,
    DatasetPlugin,
    SampleSplits,
    SourceTerms,
    lazy,
)

CUTS = ("benchmark", "scene")  # read.py's CUTS, repeated here so listing the plug-ins imports no reader


def _map_files(options: Mapping[str, object]) -> list[Path]:
    from smartpretrain.convert.lyft.map_cache import find_meta

    map_path = options.get("map_path")
    if not map_path:
        return []
    meta = options.get("meta_path")
    found = find_meta(Path(str(map_path)), Path(str(meta)) if meta else None)
    return [Path(str(map_path))] + ([found] if found is not None else [])


def _map_fingerprint(options: Mapping[str, object]) -> str:
    """Another map gives other shards, so its files' names and sizes are part of the recipe (the paths are not)."""
    digest = hashlib.sha256()
    for path in _map_files(options):
        size = path.stat().st_size if path.is_file() else -1
        digest.update(f"{path.name}\0{size}\n".encode())
    return digest.hexdigest()[:16]


def _shared_inputs(config) -> list[InputRef]:
    return [InputRef(path.name, str(path)) for path in _map_files(config.options)]


def _checked_cut(options: Mapping[str, object]) -> str:
    cut = str(options.get("cut") or "benchmark")
    if cut not in CUTS:
        raise ValueError(f"--cut must be one of {', '.join(CUTS)}, got {cut!r}")
    return cut


OPTIONS = (
    DatasetOption("map_path", Path, "The semantic map (semantic_map/semantic_map.pb, a road_network MapFragment).",
                  flag="--map", required=True, in_recipe=False, path_kind="file"),
    DatasetOption("meta_path", Path, "meta.json with world_to_ecef (default: beside the map or one folder up).",
                  flag="--meta", in_recipe=False, path_kind="file"),
    DatasetOption("map_radius_m", float, "Keep map elements within this many metres of any agent position up to the "
                  "current step.", default=100.0, flag="--map-radius"),
    DatasetOption("cut", str, "benchmark: the prediction challenge's 100 observed + 50 predicted frames per scene "
                  "(150 steps: --horizon 150 or more); scene: every frame of the scene, same current step, for "
                  "pre-training (248 steps in the release).", default="benchmark"),
    DatasetOption("cut_checked", str, "The cut, checked.", on_command_line=False, derive=_checked_cut, in_recipe=False,
                  label="--cut"),
    DatasetOption("map_fingerprint", str, "The map and meta.json files' names and sizes (derived from --map).",
                  on_command_line=False, derive=_map_fingerprint, label="--map (its files)"),
)

DATASET = DatasetPlugin(
    name="lyft",
    summary="Convert Lyft Level 5 prediction scenes (zarr, 10 Hz) with the semantic map cropped around each.",
    src_help="A scene zarr (scenes/train.zarr), a folder of them (one split each), or the dataset root.",
    source=SourceTerms(
        "Lyft Level 5 Motion Prediction Dataset", "Lyft Level 5 prediction dataset (scene zarrs + semantic map)",
        "https://woven.toyota/en/prediction-dataset", *CC_BY_NC_SA_4_0,
        "Houston, Zuidhof, Bergamini, Ye, Chen, Jain, Omari, Iglovikov, Ondruska. One Thousand and One Hours: "
        "Self-driving Motion Prediction Dataset. CoRL 2020."),
    discover=discover,
    read=lazy("smartpretrain.convert.lyft.read:read_scenario"),
    inputs=item_inputs,
    options=OPTIONS,
    shared_inputs=_shared_inputs,
    prepare=lazy("smartpretrain.convert.lyft.map_cache:preload_for"),
    write_sample=lazy("smartpretrain.convert.lyft.write:write_sample_set"),
    sample_splits=SampleSplits("train", "test"),
    sample_layout="<out>/scenes/<split>.zarr, <out>/semantic_map/semantic_map.pb and <out>/meta.json.",
    src_kind="path",
    version="0.1.0",
)
