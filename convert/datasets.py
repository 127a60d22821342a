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

Reader = Callable[[Path, str, ConvertConfig], tuple[Scenario, TrackStats]]


@dataclass(frozen=True)
class NativeFormat:
    name: str
    discover: Callable[..., dict[str, list[Path]]]
    read: Reader


def get_format(name: str) -> NativeFormat:
    if name == "argoverse2":
        from .argoverse2.discover import discover
        from .argoverse2.read import read_scenario

        return NativeFormat(name, discover, read_scenario)
    raise KeyError(f"unknown dataset {name!r}; known: argoverse2")
