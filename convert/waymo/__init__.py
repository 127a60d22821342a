"""Waymo Open Motion: TFRecord files of `Scenario` protos (the release's `scenario/` format).

`discover` finds the records (framed by `tfrecord`), `read` converts one into a schema v1 Scenario, decoding the
record bytes in bulk (`wire` finds where things are; `track_states`, `map_features`, `signals` decode them, with
the shared record helpers in `records`), and `write` writes simulated scenes in the same native format. `DATASET`
is the plug-in sp-convert finds.
"""

from __future__ import annotations

from smartpretrain.convert.plugin import DatasetPlugin, SampleSplits, SourceTerms, lazy
from smartpretrain.convert.waymo.discover import discover, item_inputs

DATASET = DatasetPlugin(
    name="waymo",
    summary="Convert Waymo Open Motion scenarios (91 steps at 10 Hz; 11 in the test split).",
    src_help="A folder of TFRecord files of Scenario protos (or one file, or a glob), or a folder of split folders.",
    source=SourceTerms(
        "Waymo Open Motion Dataset", "Waymo Open Motion Dataset, Scenario protos (TFRecord)",
        "https://waymo.com/open/", "Waymo Dataset License Agreement for Non-Commercial Use",
        "https://waymo.com/open/terms/",
        "Ettinger, Cheng, Caine, Liu, Zhao, Pradhan, Chai, Sapp, Qi, Zhou, Yang, Chouard, Sun, Ngiam, Vasudevan, "
        "McCauley, Shlens, Anguelov. Large Scale Interactive Motion Forecasting for Autonomous Driving: The Waymo "
        "Open Motion Dataset. ICCV 2021."),
    discover=discover,
    read=lazy("smartpretrain.convert.waymo.read:read_scenario"),
    inputs=item_inputs,
    write_sample=lazy("smartpretrain.convert.waymo.write:write_sample_set"),
    sample_splits=SampleSplits("training", "testing"),
    sample_layout="<out>/<split>/*.tfrecord of WOMD Scenario protos.",
    src_kind="path",
    legacy_recipe=True,
)
