"""Argoverse 1 motion forecasting: per-sequence CSVs + the two argoverse-api city vector maps (XML).

`discover` finds the CSVs; `city_map` is the parsed map of a city (the XML read by `map_xml`, each city parsed once
per process by `map_cache`, lanes found near the agents through `lane_grid`); `read` converts one CSV into a schema
v1 Scenario (map cropped around its agents); `write` writes simulated scenes in the same native layout. `DATASET`
is the plug-in sp-convert finds, with AV1's own options: the map folder and the crop radius.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from smartpretrain.convert.argoverse1.city_map import DEFAULT_MAP_RADIUS_M, map_fingerprint
from smartpretrain.convert.argoverse1.discover import discover, item_inputs, shared_inputs
from smartpretrain.convert.plugin import (
    CC_BY_NC_SA_4_0,
    DatasetOption,
    DatasetPlugin,
    SampleSplits,
    SourceTerms,
    lazy,
)


def _fingerprint_of_map_dir(options: Mapping[str, object]) -> str:
    """Other city maps give other shards, so their names and sizes are part of the recipe (the path is not)."""
    map_dir = options.get("map_dir")
    return map_fingerprint(Path(str(map_dir))) if map_dir else ""


OPTIONS = (
    DatasetOption("map_dir", Path, "Folder with the city vector maps (pruned_argoverse_MIA_10316_vector_map.xml, "
                  "pruned_argoverse_PIT_10314_vector_map.xml).", required=True, in_recipe=False, path_kind="dir"),
    DatasetOption("map_radius_m", float, "Keep lanes within this many metres of any agent position.",
                  default=DEFAULT_MAP_RADIUS_M, flag="--map-radius"),
    DatasetOption("map_fingerprint", str, "The city-map files' names and sizes (derived from --map-dir).",
                  on_command_line=False, derive=_fingerprint_of_map_dir, label="--map-dir (its map files)"),
)

DATASET = DatasetPlugin(
    name="argoverse1",
    summary="Convert Argoverse 1 forecasting sequences (50 steps at 10 Hz; 20 in test_obs) with cropped city maps.",
    src_help="An AV1 split folder of <seq>.csv files (or its data/ folder), or a folder of split folders.",
    source=SourceTerms(
        "Argoverse 1 Motion Forecasting Dataset", "Argoverse 1.1 motion forecasting (CSV sequences + vector maps)",
        "https://www.argoverse.org/av1.html", *CC_BY_NC_SA_4_0,
        "Chang, Lambert, Sangkloy, Singh, Bak, Hartnett, Wang, Carr, Lucey, Ramanan, Hays. Argoverse: 3D Tracking "
        "and Forecasting with Rich Maps. CVPR 2019."),
    discover=discover,
    read=lazy("smartpretrain.convert.argoverse1.read:read_scenario"),
    inputs=item_inputs,
    options=OPTIONS,
    shared_inputs=shared_inputs,
    prepare=lazy("smartpretrain.convert.argoverse1.map_cache:preload_for"),
    write_sample=lazy("smartpretrain.convert.argoverse1.write:write_sample_set"),
    sample_splits=SampleSplits("train", "test_obs"),
    sample_layout="<out>/<split>/data/<seq>.csv, and the city maps in <out>/maps/.",
    legacy_recipe=True,
)
