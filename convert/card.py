"""The dataset card every converted set carries in its manifest: where the data come from, under which terms, and
how they were converted.

A team handed shards and nothing else must be able to tell which dataset and release they hold, that the shards
are derived data still bound by the source's licence (the card says so; converting grants no rights), how to cite
the source, and which converter options and track policy shaped them. `sp-shards ls` prints it.
"""

from __future__ import annotations

from dataclasses import dataclass

from smartpretrain.convert.config import CONVERTER_VERSION, ConvertConfig


@dataclass(frozen=True)
class SourceTerms:
    """What the card says of one source dataset (facts from each dataset's own site)."""

    name: str
    release: str
    homepage: str
    license: str
    license_url: str
    citation: str


CC_BY_NC_SA = ("CC BY-NC-SA 4.0", "https://creativecommons.org/licenses/by-nc-sa/4.0/")
SOURCES: dict[str, SourceTerms] = {
    "argoverse1": SourceTerms(
        "Argoverse 1 Motion Forecasting Dataset", "Argoverse 1.1 motion forecasting (CSV sequences + vector maps)",
        "https://www.argoverse.org/av1.html", *CC_BY_NC_SA,
        "Chang, Lambert, Sangkloy, Singh, Bak, Hartnett, Wang, Carr, Lucey, Ramanan, Hays. Argoverse: 3D Tracking "
        "and Forecasting with Rich Maps. CVPR 2019."),
    "argoverse2": SourceTerms(
        "Argoverse 2 Motion Forecasting Dataset", "Argoverse 2 motion forecasting (scenario parquet + log map json)",
        "https://www.argoverse.org/av2.html", *CC_BY_NC_SA,
        "Wilson, Qi, Agarwal, Lambert, Singh, Khandelwal, Pan, Kumar, Hartnett, Kaesemodel Pontes, Ramanan, Carr, "
        "Hays. Argoverse 2: Next Generation Datasets for Self-Driving Perception and Forecasting. NeurIPS Datasets "
        "and Benchmarks 2021."),
    "waymo": SourceTerms(
        "Waymo Open Motion Dataset", "Waymo Open Motion Dataset, Scenario protos (TFRecord)",
        "https://waymo.com/open/", "Waymo Dataset License Agreement for Non-Commercial Use",
        "https://waymo.com/open/terms/",
        "Ettinger, Cheng, Caine, Liu, Zhao, Pradhan, Chai, Sapp, Qi, Zhou, Yang, Chouard, Sun, Ngiam, Vasudevan, "
        "McCauley, Shlens, Anguelov. Large Scale Interactive Motion Forecasting for Autonomous Driving: The Waymo "
        "Open Motion Dataset. ICCV 2021."),
}
TRACK_POLICY_MEANING = {
    "complete": "only tracks valid on every native step, plus the ego, focal and scored tracks",
    "all": "every track of the source",
}


def build_card(config: ConvertConfig) -> dict:
    """The manifest's `card` for a set converted with `config` (SCHEMA.md §1, manifest table)."""
    source = SOURCES[config.dataset]
    options = config.as_dict()
    return {
        "source": {"dataset": config.dataset, "name": source.name, "release": source.release,
                   "homepage": source.homepage, "license": source.license, "license_url": source.license_url,
                   "citation": source.citation},
        "terms": (f"These shards are derived from the {source.name} and inherit its terms ({source.license}, "
                  f"{source.license_url}): use them only as those terms allow, and cite the source."),
        "converter": {"name": f"smartpretrain.convert.{config.dataset}", "version": CONVERTER_VERSION,
                      "config_hash": config.digest(), "options": options},
        "track_policy": config.track_filter,
        "track_policy_meaning": TRACK_POLICY_MEANING[config.track_filter],
        "map_spacing_m": config.map_spacing_m,
    }
