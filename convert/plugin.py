"""What a dataset plug-in declares: one `DatasetPlugin` object says everything the rest of sp-convert needs.

A dataset is a package that exports `DATASET = DatasetPlugin(...)` (a built-in sub-package of convert/, or any
installed distribution naming it in the entry-point group `smartpretrain.datasets`; convert/datasets.py finds both).
The generic code never names a dataset: the writer reads items through `discover` / `read` / `inputs`, the
`sp-convert <name>` command and its `--help` are generated from `summary`, `src_help` and `options`,
`ConvertConfig` validates and records the options, the dataset card quotes `source`, and `sp-convert sample <name>`
calls `write_sample`.

Keep the plug-in's module light: it is imported to list the commands, so its reader and sample writer should be
`lazy("package.module:function")` references (imported at their first call) where they import parsers such as
pyarrow or protobuf. This module imports nothing heavy for the same reason.
"""

from __future__ import annotations

import importlib
import keyword
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from smartpretrain.convert.config import ConvertConfig
    from smartpretrain.convert.inputs import InputRef
    from smartpretrain.convert.tracks import TrackStats
    from smartpretrain.schema import Scenario

# (SRC, --split or None, **the plug-in's discover_options) -> split name -> the split's items (paths, or strings
# naming one scenario inside a file); raises FileNotFoundError / ValueError with a message for the user when SRC
# holds nothing of the dataset.
Discover = Callable[..., dict[str, list[str | Path]]]
# (one item, split name, config) -> the scenario and its track retention; raises SkipScenario for bad input.
Reader = Callable[[str, str, "ConvertConfig"], "tuple[Scenario, TrackStats]"]
# (output root, scenarios, seed, split, progress) -> what was written, in words.
SampleWriter = Callable[[Path, int, int, str, bool], str]

COMMAND_NAME = re.compile(r"[a-z][a-z0-9_-]*\Z")
RESERVED_COMMANDS = frozenset({"sample"})  # sp-convert's own sub-commands
CC_BY_NC_SA_4_0 = ("CC BY-NC-SA 4.0", "https://creativecommons.org/licenses/by-nc-sa/4.0/")


@dataclass(frozen=True)
class SourceTerms:
    """What the dataset card says of the source (facts from the dataset's own site): shards stay bound by them."""

    name: str
    release: str
    homepage: str
    license: str
    license_url: str
    citation: str


@dataclass(frozen=True)
class SampleSplits:
    """The splits `sp-convert sample DATASET` knows by name: the one it writes unless told, and the test split,
    which holds the history only (as the dataset's own test split does)."""

    default: str
    history_only: str


@dataclass(frozen=True)
class DatasetOption:
    """One option of a dataset's own (AV1's map folder and radius), declared once: `sp-convert <dataset>` shows it
    in its --help, and ConvertConfig takes it by `name`, checks it, fills the default and, where `in_recipe`,
    records it in every manifest's recipe (and so in the config hash that resume compares)."""

    name: str  # keyword of ConvertConfig and key in the recipe, a Python identifier
    type: type  # float, int, str, bool or Path (a Path is stored as its string)
    help: str
    default: object = None  # what ConvertConfig uses when it is not given
    flag: str = ""  # the command-line flag; "" -> "--" + name with "-" for "_"
    required: bool = False  # the command line must give it (a ConvertConfig without it is allowed: tests, notebooks)
    in_recipe: bool = True  # False for what differs between machines without changing the bytes (paths)
    on_command_line: bool = True  # False: a derived value (AV1's map fingerprint), shown in no --help
    derive: Callable[[Mapping[str, object]], object] | None = None  # its value from the other options when not given
    path_kind: Literal["dir", "file"] | None = None  # a Path that must exist as a folder / as a file
    label: str = ""  # how a recipe difference names it; "" -> the flag

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or keyword.iskeyword(self.name):
            raise ValueError(f"dataset option name {self.name!r} is not a Python identifier")
        if self.type not in (float, int, str, bool, Path):
            raise ValueError(f"dataset option {self.name}: type must be float, int, str, bool or Path")

    @property
    def cli_flag(self) -> str:
        return self.flag or "--" + self.name.replace("_", "-")

    @property
    def shown_as(self) -> str:
        return self.label or self.cli_flag


@dataclass(frozen=True)
class LazyFunction:
    """A function named `package.module:function`, imported at its first call, so that listing the plug-ins does
    not import every dataset's parsers. Picklable (it is its name), so it crosses to worker processes."""

    target: str

    def __post_init__(self) -> None:
        module, _, attribute = self.target.partition(":")
        if not module or not attribute:
            raise ValueError(f"lazy() needs 'package.module:function', got {self.target!r}")

    @property
    def module(self) -> str:
        return self.target.partition(":")[0]

    def resolve(self) -> Callable[..., Any]:
        module, _, attribute = self.target.partition(":")
        return getattr(importlib.import_module(module), attribute)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.resolve()(*args, **kwargs)


def lazy(target: str) -> LazyFunction:
    """`lazy("mypkg.read:read_scenario")`: the function, imported when first called."""
    return LazyFunction(target)


def no_shared_inputs(config: ConvertConfig) -> list[InputRef]:
    return []


@dataclass(frozen=True)
class DatasetPlugin:
    """A native dataset format: how to find its scenarios, read one, what it reads, its options, its card terms,
    and how `sp-convert sample` writes generated scenes in it (module docstring)."""

    name: str  # the command (`sp-convert NAME`), the shards' `dataset` and the output folder OUT/NAME/<split>
    summary: str  # the command's one-line help
    src_help: str  # help of the command's SRC argument
    source: SourceTerms
    discover: Discover
    read: Reader
    inputs: Callable[[str], list[InputRef]]  # the source bytes one item reads: a shard is stale when any changed
    options: tuple[DatasetOption, ...] = ()
    # Options of its own that `discover` needs, passed to it as keywords (INTERACTION: how its recordings are cut
    # into cases decides which items there are).
    discover_options: tuple[str, ...] = ()
    # Files every item may read (AV1: the city maps), checked once per shard.
    shared_inputs: Callable[[ConvertConfig], list[InputRef]] = no_shared_inputs
    # Work done once in the parent before workers start (AV1: parse the city maps, inherited through fork).
    prepare: Callable[[ConvertConfig], None] | None = None
    write_sample: SampleWriter | None = None
    sample_splits: SampleSplits | None = None
    sample_layout: str = ""  # what `sp-convert sample NAME` writes, for its --help
    src_kind: Literal["dir", "path"] = "dir"  # "dir": SRC must be an existing folder; "path": also a file or glob
    worker_modules: tuple[str, ...] = ()  # imported once by the forkserver, besides a lazy reader's own module
    converter_name: str = ""  # recorded in every scenario and card; "" -> smartpretrain.convert.NAME
    version: str = ""  # the plug-in's own version, recorded in the recipe: another version refuses to resume
    # The built-in datasets' recipes keep two keys of Argoverse 1 for every dataset (config.py, LEGACY_RECIPE).
    legacy_recipe: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        if not COMMAND_NAME.match(self.name) or self.name in RESERVED_COMMANDS:
            raise ValueError(f"dataset name {self.name!r} must be lower-case letters, digits, '-' or '_' (starting "
                             f"with a letter) and not one of sp-convert's commands ({', '.join(RESERVED_COMMANDS)})")
        names = [option.name for option in self.options]
        if len(set(names)) != len(names):
            raise ValueError(f"dataset {self.name}: two options share a name ({', '.join(names)})")
        if (self.write_sample is None) != (self.sample_splits is None):
            raise ValueError(f"dataset {self.name}: write_sample and sample_splits come together")
        if self.src_kind not in ("dir", "path"):
            raise ValueError(f"dataset {self.name}: src_kind must be 'dir' or 'path'")
        if set(self.discover_options) - set(names):
            raise ValueError(f"dataset {self.name}: discover_options names no option of it: "
                             f"{', '.join(sorted(set(self.discover_options) - set(names)))}")

    @property
    def converter(self) -> str:
        return self.converter_name or f"smartpretrain.convert.{self.name}"

    def find_items(self, src: Path, split: str | None, config: ConvertConfig) -> dict[str, list[str | Path]]:
        """`discover(src, split)`, given the options it declares (`discover_options`) from `config`."""
        return self.discover(src, split, **{name: config.option(name) for name in self.discover_options})

    def option(self, name: str) -> DatasetOption:
        for option in self.options:
            if option.name == name:
                return option
        raise KeyError(f"dataset {self.name} has no option {name!r}")

    def preload_modules(self) -> tuple[str, ...]:
        """Modules a forkserver imports once so that every worker it forks starts warm."""
        lazy_reader = (self.read.module,) if isinstance(self.read, LazyFunction) else ()
        return tuple(dict.fromkeys((*lazy_reader, *self.worker_modules)))
