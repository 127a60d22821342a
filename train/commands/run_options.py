"""The run commands' options, generated: every option of the run config class (train/runtime/run_config.py,
train/tasks/configs.py) and of every registered objective becomes a `--flag` in its group's help panel, so a new
option or an installed objective's options need no edit here.

The three sources of a run's options layer in this order: the defaults (the config class's and the objective's,
which --help shows), then `--config FILE`, then the flags given on the command line (click says which those are:
a flag left at its default does not override the file).
"""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import typer
from smartpretrain.train.runtime.objective_plugin import ObjectivePlugin
from smartpretrain.train.runtime.objectives import OBJECTIVES
from smartpretrain.train.runtime.options import GROUPS, Option, OptionError
from smartpretrain.train.runtime.run_config import RunConfig
from smartpretrain.train.tasks.config_file import read_config_file

PANELS = {"data": "Data", "model": "Model", "objective": "Objective", "optimiser": "Optimiser", "runtime": "Runtime",
          "probes": "Probes"}


def objective_panel(plugin: ObjectivePlugin) -> str:
    return f"Objective {plugin.name}"


def parameter(option: Option, panel: str) -> inspect.Parameter:
    """The typer parameter of one option: its flags, help, default (shown by --help) and panel."""
    kind = option.cli_type or option.type
    default = None if option.cli_type is not None else option.default
    if default is None and type(None) not in typing.get_args(kind):
        kind = kind | None
    info = typer.Option(default, *option.flags, help=option.help, rich_help_panel=panel,
                        show_default=default is not None)
    return inspect.Parameter(option.name, inspect.Parameter.KEYWORD_ONLY, default=info, annotation=kind)


def objective_options() -> list[tuple[ObjectivePlugin, Option]]:
    """Every registered objective's options; two objectives may not both declare a name (one flag each)."""
    owners: dict[str, ObjectivePlugin] = {}
    out = []
    for plugin in OBJECTIVES:
        for option in plugin.options:
            other = owners.setdefault(option.name, plugin)
            if other is not plugin:
                raise OptionError(f"objectives {other.name} and {plugin.name} both declare the option {option.name}")
            out.append((plugin, option))
    return out


def run_command(config: type[RunConfig], body: Callable[..., None], fixed: list[inspect.Parameter], doc: str, *,
                objectives: bool = False) -> Callable[..., None]:
    """A typer command function: `fixed` parameters (not stored in the run config: --config, --resume, ...), then
    every option of `config` (and of every objective); `body(**fixed values, given=...)` receives the options given
    on the command line as {name: value}."""
    options = list(config.options())
    extra = objective_options() if objectives else []
    run_names = {option.name for option in options}
    clashes = sorted((run_names & {option.name for _, option in extra}) | ({p.name for p in fixed} & run_names))
    if clashes:
        raise OptionError(f"options declared twice for sp-train {config.command}: {', '.join(clashes)}")
    params = [inspect.Parameter("context", inspect.Parameter.KEYWORD_ONLY, annotation=typer.Context), *fixed]
    for group in GROUPS:  # the help's sections in the order of GROUPS, each objective's after "Objective"
        params += [parameter(option, PANELS[group]) for option in options if option.group == group]
        if group == "objective":
            params += [parameter(option, objective_panel(plugin)) for plugin, option in extra]
    table = {option.name: option for option in [*options, *(option for _, option in extra)]}
    fixed_names = {p.name for p in fixed}

    def command(context: typer.Context, **values: Any) -> None:
        typed = {k: v for k, v in values.items() if k not in fixed_names and _typed(context, k)}
        body(**{k: v for k, v in values.items() if k in fixed_names}, given=cli_values(typed, table))

    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__doc__ = doc
    command.__name__ = config.command
    return command


def _typed(context: typer.Context, name: str) -> bool:
    """Whether the option `name` was given on the command line (not left at its default)."""
    source = context.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def cli_values(values: Mapping[str, Any], table: Mapping[str, Option]) -> dict[str, Any]:
    """The options given on the command line, parsed (KEY=VALUE items → a dict) and checked, a bad one a usage
    error naming its flag."""
    given = {}
    for name, value in values.items():
        option = table[name]
        try:
            parsed = option.parse(value) if option.parse is not None else value
            given[name] = option.coerce(parsed, option.first_flag)
        except OptionError as exc:
            raise typer.BadParameter(str(exc).removeprefix(f"{option.first_flag}: "),
                                     param_hint=option.first_flag) from exc
    return given


def layered(config: type[RunConfig], file: Path | None, given: Mapping[str, Any],
            options: Iterable[Option]) -> dict[str, Any]:
    """Defaults < `file` < the flags `given`: the flat option values of a new run (the defaults are filled by the
    config class)."""
    values: dict[str, Any] = {}
    if file is not None:
        try:
            values = read_config_file(file, options)
        except OptionError as exc:
            raise typer.BadParameter(str(exc), param_hint="--config") from exc
    values.update(given)
    return values


def config_option() -> inspect.Parameter:
    return inspect.Parameter("config", inspect.Parameter.KEYWORD_ONLY, annotation=Path | None, default=typer.Option(
        None, "--config", help="Read the run's options from this file: a TOML with [data], [model], [objective], "
        "[optimiser], [runtime], [probes] tables (or flat), or a run folder's config.json to repeat that run. "
        "Options given as flags override it."))
