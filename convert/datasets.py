"""The dataset registry: every `DatasetPlugin` sp-convert can name, built-in or installed beside this package.

Built-ins are the sub-packages of convert/ that export `DATASET` (argoverse1/, argoverse2/, waymo/); any installed
distribution adds one through the entry-point group `smartpretrain.datasets` (examples/dataset-plugin/ shows how).
This is the one place the generic code asks "which datasets are there": the writer, the CLI and the card look a
plug-in up here by the name a config or a command gives.
"""

from __future__ import annotations

from smartpretrain.convert.plugin import DatasetPlugin
from smartpretrain.schema.plugins import PluginError, PluginRegistry

ENTRY_POINT_GROUP = "smartpretrain.datasets"

DATASETS: PluginRegistry[DatasetPlugin] = PluginRegistry(
    kind="dataset", group=ENTRY_POINT_GROUP, builtin_package="smartpretrain.convert", attribute="DATASET",
    plugin_type=DatasetPlugin)


def get_dataset(name: str) -> DatasetPlugin:
    """The plug-in called `name`; an unknown name raises PluginError listing the known ones."""
    return DATASETS.get(name)


def sample_datasets() -> list[DatasetPlugin]:
    """The plug-ins `sp-convert sample` can write (those with a sample writer), by name."""
    return [plugin for plugin in DATASETS.plugins() if plugin.write_sample is not None]


__all__ = ["DATASETS", "ENTRY_POINT_GROUP", "PluginError", "get_dataset", "sample_datasets"]
