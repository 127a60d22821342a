"""INTERACTION (Zhan et al. 2019): lanelet2 OSM maps + track CSVs, as continuous recordings or as the prediction
benchmark's case files.

`layout` finds both layouts and names one item per case (a recording is cut into cases by `slicing`);
`track_csv` reads the track files, `lanelet_map` the maps (with lanelet2 itself); `roles` says whom a case scores
and centres on; `read` assembles one case into a schema v1 Scenario; `write` writes simulated scenes in both native
layouts (OSM by lanelet2, CSVs in the dataset's columns). `DATASET` is the plug-in sp-convert finds, with the
slicing options of its own.
"""

from __future__ import annotations

from smartpretrain.convert.interaction.layout import discover, item_inputs
from smartpretrain.convert.interaction.slicing import (
    DEFAULT_FUTURE_STEPS,
    DEFAULT_HISTORY_STEPS,
    DEFAULT_STRIDE_STEPS,
)
from smartpretrain.convert.plugin import DatasetOption, DatasetPlugin, SampleSplits, SourceTerms, lazy

OPTIONS = (
    DatasetOption("history_steps", int, "Frames of history per case; the current step is the last of them (the "
                  "benchmark's 1 s at 10 Hz).", default=DEFAULT_HISTORY_STEPS),
    DatasetOption("future_steps", int, "Frames after the history in each case cut from a recording (the "
                  "benchmark's 3 s).", default=DEFAULT_FUTURE_STEPS),
    DatasetOption("stride_steps", int, "Frames between the first frames of consecutive cases of a recording (2 s: "
                  "half-overlapping cases, the spacing of the dataset's own segmentation tool).",
                  default=DEFAULT_STRIDE_STEPS),
)

DATASET = DatasetPlugin(
    name="interaction",
    summary="Convert INTERACTION tracks (recordings cut into 1 s + 3 s cases at 10 Hz, or the benchmark's case "
            "files) with their lanelet2 maps.",
    src_help="An INTERACTION root (maps/ + recorded_trackfiles/<scene>/, and/or the benchmark's train/, val/, "
             "test_*/ folders of case CSVs), or one of those folders.",
    source=SourceTerms(
        "INTERACTION Dataset", "INTERACTION dataset v1.2 (lanelet2 maps + track CSVs: recordings and the prediction "
        "benchmark's cases)", "https://interaction-dataset.com/",
        "INTERACTION Dataset license (non-commercial research use only)", "https://interaction-dataset.com/",
        "Zhan, Sun, Wang, Shi, Clausse, Naumann, Kümmerle, Königshof, Stiller, de La Fortelle, Tomizuka. "
        "INTERACTION Dataset: An INTERnational, Adversarial and Cooperative moTION Dataset in Interactive Driving "
        "Scenarios with Semantic Maps. arXiv:1910.03088, 2019."),
    discover=discover,
    read=lazy("smartpretrain.convert.interaction.read:read_scenario"),
    inputs=item_inputs,
    options=OPTIONS,
    discover_options=("history_steps", "future_steps", "stride_steps"),
    write_sample=lazy("smartpretrain.convert.interaction.write:write_sample_set"),
    sample_splits=SampleSplits("recorded", "test_multi-agent"),
    sample_layout="<out>/maps/<scene>.osm (lanelet2) with <out>/recorded_trackfiles/<scene>/*_tracks_000.csv "
                  "(--split recorded), or <out>/<split>/<scene>_<train|val|obs>.csv case files (train, val, test_*).",
)
