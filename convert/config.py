"""Converter options that change the bytes of the output, and their hash recorded in every manifest."""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from types import MappingProxyType

from smartpretrain.convert.datasets import get_dataset
from smartpretrain.convert.plugin import DatasetOption, DatasetPlugin
from smartpretrain.schema import DEFAULT_CODEC, SCHEMA_VERSION
from smartpretrain.schema.plugins import PluginError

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


# Schema 1.x manifests record, for EVERY dataset, the two recipe keys Argoverse 1 had before datasets became
# plug-ins (`map_radius_m`, `map_fingerprint`: None and "" for the others). The recipe hash covers them, and an
# existing shard folder is resumed or refused by comparing that hash: dropping the keys would refuse every folder
# converted before. So the built-in plug-ins (`legacy_recipe=True`) keep them, in this order, filled from their
# own options where they have them; a new plug-in's recipe holds only its own options.
LEGACY_RECIPE: dict[str, object] = {"map_radius_m": None, "map_fingerprint": ""}
GENERIC_FIELDS = ("dataset", "map_spacing_m", "map_tolerance_m", "horizon", "track_filter", "shard_size", "codec",
                  "dataset_options")


@dataclass(frozen=True, init=False)
class ConvertConfig:
    """Everything that determines a converted scenario; paths, workers and parts do not belong here.

    The dataset's own options (its plug-in's `options`) are keywords too: `ConvertConfig("argoverse1",
    map_dir=..., map_radius_m=50.0)`; read them with `option(name)`. Unknown ones are refused, naming the known.
    """

    dataset: str
    map_spacing_m: float = DEFAULT_MAP_SPACING_M
    map_tolerance_m: float = 0.05
    horizon: int = DEFAULT_HORIZON
    track_filter: str = "complete"
    shard_size: int = 256
    codec: str = DEFAULT_CODEC
    # The plug-in's options as given or defaulted, in its order; derived ones only where given (else computed
    # from the others, so `dataclasses.replace(config, map_dir=...)` derives them again).
    dataset_options: tuple[tuple[str, object], ...] = ()

    def __init__(self, dataset: str, map_spacing_m: float = DEFAULT_MAP_SPACING_M, map_tolerance_m: float = 0.05,
                 horizon: int = DEFAULT_HORIZON, track_filter: str = "complete", shard_size: int = 256,
                 codec: str = DEFAULT_CODEC, dataset_options: tuple[tuple[str, object], ...] = (),
                 **options: object) -> None:
        for name, value in (("dataset", dataset), ("map_spacing_m", map_spacing_m),
                            ("map_tolerance_m", map_tolerance_m), ("horizon", horizon), ("track_filter", track_filter),
                            ("shard_size", shard_size), ("codec", codec)):
            object.__setattr__(self, name, value)
        self._check()
        given, derived = resolve_options(self.plugin, {**dict(dataset_options), **options})
        object.__setattr__(self, "dataset_options", given)
        object.__setattr__(self, "_derived", derived)

    def _check(self) -> None:
        if self.track_filter not in TRACK_POLICIES:
            raise ValueError(f"--tracks must be one of {TRACK_POLICIES}, got {self.track_filter!r}")
        # The recipe is JSON in every manifest: inf / nan would be written as Infinity / NaN, which is not JSON.
        if not (math.isfinite(self.map_spacing_m) and self.map_spacing_m > 0):
            raise ValueError(f"--map-spacing must be a finite number of metres > 0, got {self.map_spacing_m}")
        if not (math.isfinite(self.map_tolerance_m) and self.map_tolerance_m > 0):
            raise ValueError(f"map tolerance must be a finite number of metres > 0, got {self.map_tolerance_m}")
        minimum = MIN_MAP_SPACING_FACTOR * self.map_tolerance_m
        if self.map_spacing_m < minimum:
            raise ValueError(f"--map-spacing {self.map_spacing_m:g} m is below {minimum:g} m: the map keeps its shape "
                             f"within {self.map_tolerance_m:g} m at any spacing up to {minimum:g} m, so a finer one "
                             f"only multiplies the map points (and the shard bytes)")
        if self.horizon < 1 or self.shard_size < 1:
            raise ValueError("--horizon and --shard-size must be >= 1")

    @property
    def plugin(self) -> DatasetPlugin:
        try:
            return get_dataset(self.dataset)
        except PluginError as exc:
            raise ValueError(str(exc)) from exc

    @property
    def options(self) -> MappingProxyType:
        """Every option of the dataset's plug-in, by name (derived ones computed)."""
        return MappingProxyType({**dict(self.dataset_options), **self._derived})

    def option(self, name: str) -> object:
        try:
            return self.options[name]
        except KeyError:
            raise KeyError(f"dataset {self.dataset} has no option {name!r}") from None

    def as_dict(self) -> dict:
        """The recipe: what a manifest records (its `converter` block) and what the config hash covers."""
        plugin = self.plugin
        recipe: dict[str, object] = {"dataset": self.dataset, "map_spacing_m": self.map_spacing_m,
                                     "map_tolerance_m": self.map_tolerance_m, "horizon": self.horizon,
                                     "track_filter": self.track_filter, "shard_size": self.shard_size,
                                     "codec": self.codec}
        if plugin.legacy_recipe:
            recipe.update(LEGACY_RECIPE)
        options = self.options
        recipe.update((option.name, options[option.name]) for option in plugin.options if option.in_recipe)
        if plugin.version:
            recipe["plugin_version"] = plugin.version
        return {**recipe, "converter_version": CONVERTER_VERSION, "schema_version": SCHEMA_VERSION}

    @cached_property
    def _digest(self) -> str:
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def digest(self) -> str:
        """Short stable hash: two shard sets with the same digest were made by the same recipe."""
        return self._digest

    def converter_meta(self) -> dict[str, str]:
        plugin = self.plugin
        return {"name": plugin.converter, "version": plugin.version or CONVERTER_VERSION,
                "config_hash": self.digest()}


def resolve_options(plugin: DatasetPlugin, given: dict[str, object]
                    ) -> tuple[tuple[tuple[str, object], ...], dict[str, object]]:
    """(the plug-in's options as given or defaulted, checked and in its order; the derived ones not given)."""
    known = {option.name: option for option in plugin.options}
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise TypeError(f"dataset {plugin.name} has no option {', '.join(unknown)}; its options: "
                        f"{', '.join(known) or 'none'}")
    clash = sorted(set(known) & set(GENERIC_FIELDS))
    if clash:
        raise PluginError(f"dataset {plugin.name} declares options named like ConvertConfig's own: "
                          f"{', '.join(clash)}")
    values = {name: _checked(known[name], value) for name, value in given.items()}
    derive = [o for o in plugin.options if o.derive is not None and o.name not in values]
    stored = tuple((o.name, values.get(o.name, o.default)) for o in plugin.options if o not in derive)
    derived = {o.name: _checked(o, o.derive(dict(stored))) for o in derive if o.derive is not None}
    return stored, derived


def _checked(option: DatasetOption, value: object) -> object:
    """`value` as the option's type (a Path as its string); a float must be finite (the recipe is JSON)."""
    if value is None:
        return None
    try:
        if option.type is float:
            value = float(value)  # type: ignore[arg-type]
            if not math.isfinite(value):
                raise ValueError("not a finite number")
        elif option.type is Path:
            value = os.fspath(value)  # type: ignore[arg-type]
        else:
            value = option.type(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{option.cli_flag} must be a finite {option.type.__name__}, got {value!r} ({exc})") from exc
    return value


# How each generic recipe key is set on the command line, for messages that say which options differ (a dataset's
# own options are named by their plug-in).
OPTION_NAMES = {"dataset": "dataset", "map_spacing_m": "--map-spacing", "map_tolerance_m": "map tolerance",
                "horizon": "--horizon", "track_filter": "--tracks", "shard_size": "--shard-size",
                "codec": "--codec", "converter_version": "converter version", "schema_version": "schema version",
                "plugin_version": "dataset plug-in version"}


def config_differences(stored: dict, config: ConvertConfig) -> list[str]:
    """What differs between a stored recipe (a manifest's `converter` block) and `config`, one item per option:
    `--tracks all (in the folder) vs complete (now)`."""
    now = config.as_dict()
    names = {**OPTION_NAMES, **{option.name: option.shown_as for option in config.plugin.options}}
    keys = [k for k in names if k in stored or k in now]
    keys += sorted(k for k in set(stored) | set(now) if k not in names and k != "config_hash")
    return [f"{names.get(k, k)} {_shown(stored.get(k))} (in the folder) vs {_shown(now.get(k))} (now)"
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
