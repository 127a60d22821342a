"""Converter options that change the bytes of the output, and their hash recorded in every manifest."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from functools import cached_property

from smartpretrain.schema import DEFAULT_CODEC, SCHEMA_VERSION

CONVERTER_VERSION = "0.2.0"
TRACK_POLICIES = ("complete", "all")
# One padded length for every dataset (the longest native one, AV2's 110 steps), so shard sets of different
# datasets batch together; a user may choose another.
DEFAULT_HORIZON = 110
# Map spacing limits. The resampler keeps every polyline within `map_tolerance_m` (5 cm) of its source; with a
# spacing of at most twice that, every chord already lies within it, so a finer spacing cannot make a map more
# faithful: it only multiplies the points (1 mm wrote 88 MiB for 2 AV2 scenarios, issue 13), and is refused.
# Map bytes grow as 1 / spacing, and the sources' own point spacing is ~0.5 m (WOMD) or coarser, so below
# WARN_MAP_SPACING_M a run says how many times the default's points it will write.
MIN_MAP_SPACING_FACTOR = 2.0
DEFAULT_MAP_SPACING_M = 1.0
WARN_MAP_SPACING_M = 0.5


@dataclass(frozen=True)
class ConvertConfig:
    """Everything that determines a converted scenario; paths, workers and parts do not belong here."""

    dataset: str
    map_spacing_m: float = DEFAULT_MAP_SPACING_M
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
        minimum = MIN_MAP_SPACING_FACTOR * self.map_tolerance_m
        if self.map_spacing_m < minimum:
            raise ValueError(f"--map-spacing {self.map_spacing_m:g} m is below {minimum:g} m: the map keeps its shape "
                             f"within {self.map_tolerance_m:g} m at any spacing up to {minimum:g} m, so a finer one "
                             f"only multiplies the map points (and the shard bytes)")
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


# How each recipe key is set on the command line, for messages that say which options differ.
OPTION_NAMES = {"dataset": "dataset", "map_spacing_m": "--map-spacing", "map_tolerance_m": "map tolerance",
                "horizon": "--horizon", "track_filter": "--tracks", "shard_size": "--shard-size",
                "codec": "--codec", "map_radius_m": "--map-radius", "map_fingerprint": "--map-dir (its map files)",
                "converter_version": "converter version", "schema_version": "schema version"}


def config_differences(stored: dict, config: ConvertConfig) -> list[str]:
    """What differs between a stored recipe (a manifest's `converter` block) and `config`, one item per option:
    `--tracks all (in the folder) vs complete (now)`."""
    now = config.as_dict()
    keys = [k for k in OPTION_NAMES if k in stored or k in now]
    keys += sorted(k for k in set(stored) | set(now) if k not in OPTION_NAMES and k != "config_hash")
    return [f"{OPTION_NAMES.get(k, k)} {_shown(stored.get(k))} (in the folder) vs {_shown(now.get(k))} (now)"
            for k in keys if stored.get(k) != now.get(k)]


def _shown(value: object) -> str:
    return "unset" if value in (None, "") else str(value)


def map_spacing_warning(spacing_m: float) -> str | None:
    """The warning for a spacing that is allowed but makes large maps (None for a usual one)."""
    if spacing_m >= WARN_MAP_SPACING_M:
        return None
    return (f"--map-spacing {spacing_m:g} m writes ~{DEFAULT_MAP_SPACING_M / spacing_m:.0f}x the map points of the "
            f"default {DEFAULT_MAP_SPACING_M:g} m (map bytes grow as 1/spacing; the sources' own points are ~0.5 m "
            f"apart or more)")
