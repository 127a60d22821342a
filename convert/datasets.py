"""Registry of native formats: name -> how to find its scenarios, which files each reads, how to read one, and
how `sp-convert sample` writes generated scenes in it.

The only place that names datasets; the writer and the CLI look them up here, so a new format is one entry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.inputs import InputRef
from smartpretrain.convert.tracks import TrackStats
from smartpretrain.schema import Scenario

# A reader takes one input item (a path, or "path#record" for formats with many scenarios per file).
Reader = Callable[[str, str, ConvertConfig], tuple[Scenario, TrackStats]]
# A sample writer takes (output root, scenarios, seed, split, progress) and returns what it wrote, in words.
SampleWriter = Callable[[Path, int, int, str, bool], str]
DATASETS = ("argoverse1", "argoverse2", "waymo")


def _no_shared_inputs(config: ConvertConfig) -> list[InputRef]:
    return []


@dataclass(frozen=True)
class NativeFormat:
    name: str
    discover: Callable[..., dict[str, list[str | Path]]]
    read: Reader
    # The source bytes one item is read from (a shard is stale when any of them changed since it was written).
    inputs: Callable[[str], list[InputRef]]
    # Work done once in the parent before workers start (AV1: parse the city maps, inherited through fork).
    prepare: Callable[[ConvertConfig], None] | None = None
    # Files every item may read (AV1: the city maps), checked once per shard.
    shared_inputs: Callable[[ConvertConfig], list[InputRef]] = _no_shared_inputs


def get_format(name: str) -> NativeFormat:
    """Import only the format asked for: each pulls its own parsers (pyarrow, polars, protobuf)."""
    if name == "argoverse2":
        from smartpretrain.convert.argoverse2.discover import discover, item_inputs
        from smartpretrain.convert.argoverse2.read import read_scenario
    elif name == "argoverse1":
        from smartpretrain.convert.argoverse1.discover import discover, item_inputs, shared_inputs
        from smartpretrain.convert.argoverse1.read import prepare, read_scenario

        return NativeFormat(name, discover, read_scenario, item_inputs, prepare, shared_inputs)
    elif name == "waymo":
        from smartpretrain.convert.waymo.discover import discover, item_inputs
        from smartpretrain.convert.waymo.read import read_scenario
    else:
        raise KeyError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
    return NativeFormat(name, discover, read_scenario, item_inputs)


@dataclass(frozen=True)
class SampleSplits:
    """The splits `sp-convert sample DATASET` knows by name: the one it writes unless told, and the test split,
    which holds the history only (as the dataset's own test split does)."""

    default: str
    history_only: str


SAMPLE_SPLITS: dict[str, SampleSplits] = {
    "argoverse1": SampleSplits("train", "test_obs"),
    "argoverse2": SampleSplits("train", "test"),
    "waymo": SampleSplits("training", "testing"),
}


def get_sample_writer(name: str) -> SampleWriter:
    """Import only the writer asked for: each pulls its own serializer (av2 + pandas, polars, the WOMD protos)."""
    if name == "argoverse2":
        from smartpretrain.convert.argoverse2.write import write_sample_set
    elif name == "argoverse1":
        from smartpretrain.convert.argoverse1.write import write_sample_set
    elif name == "waymo":
        from smartpretrain.convert.waymo.write import write_sample_set
    else:
        raise KeyError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
    return write_sample_set
