"""Registry of native formats: name -> how to find its scenarios and how to read one.

The only place that names datasets; the writer and the CLI look them up here, so a new format is one entry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..schema import Scenario
from .config import ConvertConfig
from .tracks import TrackStats

# A reader takes one input item (a path, or "path#record" for formats with many scenarios per file).
Reader = Callable[[str, str, ConvertConfig], tuple[Scenario, TrackStats]]
DATASETS = ("argoverse1", "argoverse2", "waymo")


@dataclass(frozen=True)
class NativeFormat:
    name: str
    discover: Callable[..., dict[str, list[str | Path]]]
    read: Reader
    # Work done once in the parent before workers start (AV1: parse the city maps, inherited through fork).
    prepare: Callable[[ConvertConfig], None] | None = None


def get_format(name: str) -> NativeFormat:
    """Import only the format asked for: each pulls its own parsers (pyarrow, polars, protobuf)."""
    if name == "argoverse2":
        from .argoverse2.discover import discover
        from .argoverse2.read import read_scenario
    elif name == "argoverse1":
        from .argoverse1.discover import discover
        from .argoverse1.read import prepare, read_scenario

        return NativeFormat(name, discover, read_scenario, prepare)
    elif name == "waymo":
        from .waymo.discover import discover
        from .waymo.read import read_scenario
    else:
        raise KeyError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
    return NativeFormat(name, discover, read_scenario)
