"""Converter options that change the bytes of the output, and their hash recorded in every manifest."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from functools import cached_property

from ..schema import DEFAULT_CODEC, SCHEMA_VERSION

CONVERTER_VERSION = "0.1.0"
TRACK_POLICIES = ("complete", "all")


@dataclass(frozen=True)
class ConvertConfig:
    """Everything that determines a converted scenario; paths, workers and parts do not belong here."""

    dataset: str
    map_spacing_m: float = 1.0
    map_tolerance_m: float = 0.05
    horizon: int = 110
    track_filter: str = "complete"
    shard_size: int = 256
    codec: str = DEFAULT_CODEC

    def __post_init__(self) -> None:
        if self.track_filter not in TRACK_POLICIES:
            raise ValueError(f"--tracks must be one of {TRACK_POLICIES}, got {self.track_filter!r}")
        if not self.map_spacing_m > 0:
            raise ValueError(f"--map-spacing must be > 0, got {self.map_spacing_m}")
        if self.horizon < 1 or self.shard_size < 1:
            raise ValueError("--horizon and --shard-size must be >= 1")

    def as_dict(self) -> dict:
        return {**asdict(self), "converter_version": CONVERTER_VERSION, "schema_version": SCHEMA_VERSION}

    @cached_property
    def _digest(self) -> str:
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def digest(self) -> str:
        """Short stable hash: two shard sets with the same digest were made by the same recipe."""
        return self._digest

    def converter_meta(self) -> dict[str, str]:
        return {"name": f"smartpretrain.convert.{self.dataset}", "version": CONVERTER_VERSION,
                "config_hash": self.digest()}
