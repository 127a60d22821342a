"""Argoverse 2 motion forecasting: one folder per scenario, `scenario_<id>.parquet` + `log_map_archive_<id>.json`.

`discover` finds the scenario folders, `read` converts one into a schema v1 Scenario, `write` writes simulated
scenes in the same native layout (the parquet by av2's own serializer). `DATASET` is the plug-in sp-convert finds.
"""

from __future__ import annotations

from smartpretrain.convert.argoverse2.discover import discover, item_inputs
from smartpretrain.convert.plugin import CC_BY_NC_SA_4_0, DatasetPlugin, SampleSplits, SourceTerms, lazy

DATASET = DatasetPlugin(
    name="argoverse2",
    summary="Convert Argoverse 2 motion-forecasting scenarios (110 steps at 10 Hz; 50 in the test split).",
    src_help="An AV2 split folder of <id>/scenario_<id>.parquet + log_map_archive_<id>.json, or a folder of split "
             "folders.",
    source=SourceTerms(
        "Argoverse 2 Motion Forecasting Dataset", "Argoverse 2 motion forecasting (scenario parquet + log map json)",
        "https://www.argoverse.org/av2.html", *CC_BY_NC_SA_4_0,
        "Wilson, Qi, Agarwal, Lambert, Singh, Khandelwal, Pan, Kumar, Hartnett, Kaesemodel Pontes, Ramanan, Carr, "
        "Hays. Argoverse 2: Next Generation Datasets for Self-Driving Perception and Forecasting. NeurIPS Datasets "
        "and Benchmarks 2021."),
    discover=discover,
    read=lazy("smartpretrain.convert.argoverse2.read:read_scenario"),
    inputs=item_inputs,
    write_sample=lazy("smartpretrain.convert.argoverse2.write:write_sample_set"),
    sample_splits=SampleSplits("train", "test"),
    sample_layout="<out>/<split>/<id>/ (parquet by av2's own serializer + map json).",
    legacy_recipe=True,
)
