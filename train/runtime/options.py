"""One option of a run, as data: what `sp-train` shows in `--help`, what a run.toml may set, what config.json stores.

A run's options are declared once, in tables (train/tasks/run_options.py for the options every run has, an
objective's own in its plug-in: train/runtime/objective_plugin.py). The CLI is generated from the tables, the
config files are checked against them, and each value is checked and converted here (`Option.coerce`), so a
value read from TOML or JSON is what the CLI would have given (a float for an integer written as `1`, a tuple
for a list). Torch-free: `sp-train --help` reads them.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

# The concerns a run's options are grouped by, in --help and in a run.toml ([data], [model], ...).
GROUPS = ("data", "model", "objective", "optimiser", "runtime", "probes")


class OptionError(ValueError):
    """A value that does not fit its option; the message names the option, where the value came from and why."""


@dataclass(frozen=True)
class Option:
    name: str  # the key in config.json and run.toml, and the run config's field (or objective option) name
    help: str
    type: Any = str  # the value's type as the CLI parses it: int, float, str, bool, list[str], tuple[float, ...]
    default: Any = None  # an unset option's value (None: decided when the run starts, e.g. from the recipe)
    group: str = "runtime"  # one of GROUPS
    flag: str | None = None  # CLI spelling, e.g. "--weight" or "--ordered/--unordered"; None: --name-with-dashes
    choices: tuple[str, ...] = ()  # the values a str option accepts (empty: any)
    parse: Callable[[Any], Any] | None = None  # CLI value -> option value (e.g. KEY=VALUE items -> a dict)
    cli_type: Any = None  # the CLI's type where it differs from `type` (KEY=VALUE items for a dict)
    minimum: float | None = None  # the smallest value a number option accepts (None: any)
    # May a resumed run be given another value? Only options that change neither what a step computes nor which
    # samples it reads (workers, logging, checkpoints, what to do on a bad step); any other option given again on
    # --resume must equal the run's (runtime/resume_check.py).
    resumable: bool = False

    def __post_init__(self) -> None:
        if self.group not in GROUPS:
            raise ValueError(f"option {self.name!r}: group must be one of {', '.join(GROUPS)}, got {self.group!r}")

    @property
    def flags(self) -> tuple[str, ...]:
        """The CLI declarations: ("--batch-size",) or ("--tcl/--no-tcl",)."""
        if self.flag is not None:
            return (self.flag,)
        dashed = "--" + self.name.replace("_", "-")
        return (f"{dashed}/--no-{dashed[2:]}",) if self.type is bool else (dashed,)

    @property
    def first_flag(self) -> str:
        """How a message names the option on the command line (`--tcl`, `--weight`)."""
        return self.flags[0].split("/")[0]

    def coerce(self, value: Any, where: str) -> Any:
        """`value` checked against the option's type and choices; None only where the default is None."""
        if value is None:
            if self.default is None:
                return None
            raise OptionError(f"{where}: {self.name} cannot be null (its default is {self.default!r})")
        try:
            checked = _coerce(self.type, value)
        except (TypeError, ValueError) as exc:
            raise OptionError(f"{where}: {self.name} = {value!r}: {exc}") from None
        if self.choices and checked not in self.choices:
            raise OptionError(f"{where}: {self.name} must be one of {', '.join(self.choices)}, got {checked!r}")
        self.check_bounds(checked, where)
        return checked

    def check_bounds(self, value: Any, where: str) -> None:
        """A number below `minimum` is refused, naming the option and the bound (a batch of 0 scenarios, a
        negative seed, a checkpoint every 0 steps would fail later, deep inside a run)."""
        if isinstance(value, list | tuple):
            for item in value:
                self.check_bounds(item, where)
            return
        if self.minimum is None or value is None or isinstance(value, bool) or not isinstance(value, int | float):
            return
        if value < self.minimum:
            bound = int(self.minimum) if float(self.minimum).is_integer() else self.minimum
            raise OptionError(f"{where}: {self.name} must be >= {bound}, got {value!r}")


def _coerce(kind: Any, value: Any) -> Any:
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value)
            except (TypeError, ValueError) as exc:
                errors.append(str(exc))
        raise ValueError("; ".join(errors))
    if kind is bool:
        if not isinstance(value, bool):
            raise TypeError("expected true or false")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError("expected an integer")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError("expected a number")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise TypeError("expected a string")
        return value
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise TypeError("expected a list")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ValueError(f"expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(a, v) for a, v in zip(args, value, strict=True))
        items = [_coerce(args[0], v) for v in value] if args else list(value)
        return tuple(items) if origin is tuple else items
    if kind is dict or origin is dict:
        if not isinstance(value, dict):
            raise TypeError("expected a table of KEY = VALUE")
        return {str(k): v for k, v in value.items()}
    raise TypeError(f"options of type {kind!r} are not supported")


@dataclass(frozen=True)
class OptionSpec:
    """What a run config's field says about itself beyond its type and default (see `option`)."""

    help: str
    group: str
    flag: str | None = None
    choices: tuple[str, ...] = ()
    cli_type: Any = None
    parse: Callable[[Any], Any] | None = None
    minimum: float | None = None
    resumable: bool = False


def option(default: Any = dataclasses.MISSING, *, help: str, group: str, flag: str | None = None,
           choices: tuple[str, ...] = (), cli_type: Any = None, parse: Callable[[Any], Any] | None = None,
           default_factory: Any = dataclasses.MISSING, minimum: float | None = None,
           resumable: bool = False) -> Any:
    """A run config field that is also an option: its help, group, bounds and resume rule next to its default,
    written once."""
    metadata = {"option": OptionSpec(help, group, flag, choices, cli_type, parse, minimum, resumable)}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def options_of(config: type) -> tuple[Option, ...]:
    """The options of a run config class, from its fields (type from the annotation, default from the field)."""
    hints = typing.get_type_hints(config)
    out = []
    for f in dataclasses.fields(config):
        spec = f.metadata.get("option")
        if spec is None:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None  # required (shards): no default to show
        out.append(Option(f.name, spec.help, hints[f.name], default, spec.group, spec.flag, spec.choices,
                          spec.parse, cli_type=spec.cli_type, minimum=spec.minimum, resumable=spec.resumable))
    return tuple(out)
