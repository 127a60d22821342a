"""Converter options that change the bytes of the output, and their hash recorded in every manifest."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from functools import cached_property

from ..schema import DEFAULT_CODEC, SCHEMA_VERSION

CONVERTER_VERSION = "0.1.0"
TRACK_POLICIES = ("complete", "all")
# One padded length for every dataset (the longest native one, AV2's 110 steps), so shard sets of different
# datasets batch together; a user may choose another.
DEFAULT_HORIZON = 110


@dataclass(frozen=True)
class ConvertConfig:
    """Everything that determines a converted scenario; paths, workers and parts do not belong here."""

    dataset: str
    map_spacing_m: float = 1.0
    map_tolerance_m: float = 0.05
    horizon: int = DEFAULT_HORIZON
    track_filter: str = "complete"
    shard_size: int = 256
    codec: str = DEFAULT_CODEC
    # Dataset-specific (None where a format has no such notion). AV1 crops its city maps to this radius.
    map_radius_m: float | None = None
    # Where external maps live (AV1): a path, so not part of the recipe; `map_fingerprint` (file names and sizes,
    # set by the caller) is, because other maps give other bytes.
    map_dir: str | None = field(default=None, compare=False)
    map_fingerprint: str = ""

    def __post_init__(self) -> None:
        if self.track_filter not in TRACK_POLICIES:
            raise ValueError(f"--tracks must be one of {TRACK_POLICIES}, got {self.track_filter!r}")
        if not self.map_spacing_m > 0:
            raise ValueError(f"--map-spacing must be > 0, got {self.map_spacing_m}")
        if self.horizon < 1 or self.shard_size < 1:
            raise ValueError("--horizon and --shard-size must be >= 1")

    def as_dict(self) -> dict:
        recipe = {k: v for k, v in asdict(self).items() if k != "map_dir"}
        return {**recipe, "converter_version": CONVERTER_VERSION, "schema_version": SCHEMA_VERSION}

    @cached_property
    def _digest(self) -> str:
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def digest(self) -> str:
        """Short stable hash: two shard sets with the same digest were made by the same recipe."""
        return self._digest

    def converter_meta(self) -> dict[str, str]:
        return {"name": f"smartpretrain.convert.{self.dataset}", "version": CONVERTER_VERSION,
                "config_hash": self.digest()}
