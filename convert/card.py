"""The dataset card every converted set carries in its manifest: where the data come from, under which terms, and
how they were converted.

A team handed shards and nothing else must be able to tell which dataset and release they hold, that the shards
are derived data still bound by the source's licence (the card says so; converting grants no rights), how to cite
the source, and which converter options and track policy shaped them. `sp-shards ls` prints it.
"""

from __future__ import annotations

from smartpretrain.convert.config import ConvertConfig

TRACK_POLICY_MEANING = {
    "complete": "only tracks valid on every native step, plus the ego, focal and scored tracks",
    "all": "every track of the source",
}


def build_card(config: ConvertConfig) -> dict:
    """The manifest's `card` for a set converted with `config` (SCHEMA.md §1, manifest table)."""
    source = config.plugin.source  # each plug-in's SourceTerms (convert/plugin.py)
    options = config.as_dict()
    converter = config.converter_meta()
    return {
        "source": {"dataset": config.dataset, "name": source.name, "release": source.release,
                   "homepage": source.homepage, "license": source.license, "license_url": source.license_url,
                   "citation": source.citation},
        "terms": (f"These shards are derived from the {source.name} and inherit its terms ({source.license}, "
                  f"{source.license_url}): use them only as those terms allow, and cite the source."),
        "converter": {**converter, "options": options},
        "track_policy": config.track_filter,
        "track_policy_meaning": TRACK_POLICY_MEANING[config.track_filter],
        "map_spacing_m": config.map_spacing_m,
    }
