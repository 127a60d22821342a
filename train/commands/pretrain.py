"""`sp-train pretrain`: its options generated from PretrainConfig and the registered objectives (run_options.py)."""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any

import typer
from smartpretrain.schema.plugins import PluginError
from smartpretrain.train.commands.common import (
    check_tensorboard,
    clear_errors,
    is_main_process,
    refuse_used_out,
    resumed_config,
    run_output_parameters,
)
from smartpretrain.train.commands.run_options import config_option, layered, objective_options, run_command
from smartpretrain.train.runtime.objectives import OBJECTIVES
from smartpretrain.train.runtime.options import OptionError
from smartpretrain.train.tasks.configs import DEFAULT_OBJECTIVE, PretrainConfig

DOC = """Pre-train a backbone on the mixed shard sets with a registered objective: SmartPretrain (default: window
pairs, TCL + TRL, online and momentum branches) or, e.g., --objective mae (the model's own masked autoencoder on
whole scenarios, Forecast-MAE's). Every option can also come from --config FILE.

Under torchrun (`torchrun --nproc-per-node 8 -m smartpretrain.train.cli pretrain ...`, or `make pretrain
GPUS=8`) every process is one DDP rank; --batch-size is per rank.
"""


def fixed_parameters() -> list[inspect.Parameter]:
    keyword = inspect.Parameter.KEYWORD_ONLY
    return [
        config_option(),
        inspect.Parameter("resume", keyword, annotation=Path | None, default=typer.Option(
            None, help="Continue a run in its folder (from its last checkpoint, or from a checkpoint file of it), "
            "with its stored options: an option given again must have the run's value, except --workers, "
            "--log-every, --checkpoint-every, --on-nonfinite, --skip-corrupt, --device, --compile, the probes and "
            "where --shards are (their contents are checked).")),
        inspect.Parameter("stop_after_steps", keyword, annotation=int | None, default=typer.Option(
            None, help="Leave after N steps with a checkpoint (schedules unchanged; --resume goes on).")),
        *run_output_parameters(),
    ]


def new_config(file: Path | None, given: dict[str, Any]) -> PretrainConfig:
    """The config of a new run: defaults < --config < flags; an objective's flag given for another objective is
    refused, naming both."""
    values = layered(PretrainConfig, file, given, [*PretrainConfig.options(),
                                                   *(option for _, option in objective_options())])
    name = values.get("objective", DEFAULT_OBJECTIVE)
    if name not in OBJECTIVES:
        raise typer.BadParameter(f"one of {', '.join(OBJECTIVES.names())}, got {name!r}", param_hint="--objective")
    for plugin, option in objective_options():
        if option.name in given and plugin.name != name:
            raise typer.BadParameter(f"an option of --objective {plugin.name}, and this run's objective is {name}",
                                     param_hint=option.first_flag)
    try:
        config = PretrainConfig.from_options(values, str(file) if file else "options",
                                             warn=lambda m: typer.echo(f"warning: {m}", err=True))
    except OptionError as exc:
        raise typer.BadParameter(str(exc), param_hint="--config" if file else None) from exc
    if config.weights and len(config.weights) != len(config.shards):
        raise typer.BadParameter(f"{len(config.weights)} weights for {len(config.shards)} --shards",
                                 param_hint="--weight")
    if config.probe_every and not config.probe_shards:
        raise typer.BadParameter("--probe-every needs --probe-shards", param_hint="--probe-shards")
    return config


def run(*, config: Path | None, resume: Path | None, stop_after_steps: int | None, progress: bool,
        tensorboard: bool | None, given: dict[str, Any]) -> None:
    from smartpretrain.train.tasks.pretrain import pretrain

    to_tensorboard = check_tensorboard(tensorboard)
    if resume is not None:
        if config is not None:
            raise typer.BadParameter("--resume continues a run with its stored config; --config starts a new one",
                                     param_hint="--config")
        run_config = resumed_config(PretrainConfig, resume, given)
    else:
        if "shards" not in given and config is None:
            raise typer.BadParameter("give at least one --shards", param_hint="--shards")
        run_config = new_config(config, given)
    with clear_errors():
        if resume is None:
            run_config.check_backbone()
            refuse_used_out(run_config.out)
        summary = pretrain(run_config, resume=resume, stop_after_steps=stop_after_steps, progress=progress,
                           tensorboard=to_tensorboard)
    if is_main_process():
        typer.echo(json.dumps(summary, indent=2))


def objective_help() -> str:
    """--objective's help: every registered objective with its one line, the default first."""
    ranked = sorted(OBJECTIVES, key=lambda p: (p.name != DEFAULT_OBJECTIVE, p.name))
    return "The pre-training objective, one of: " + "; ".join(f"{p.name}: {p.help}" for p in ranked) + "."


def command() -> Any:
    """The generated `pretrain` command. An objective plug-in that cannot be loaded leaves a command without the
    objectives' options whose runs stop with one line naming the plug-in (its help still shows)."""
    try:
        made = run_command(PretrainConfig, run, fixed_parameters(), DOC, objectives=True)
    except (PluginError, OptionError) as exc:
        failure = exc

        def refuse(**values: Any) -> None:
            with clear_errors():
                raise failure

        return run_command(PretrainConfig, refuse, fixed_parameters(), f"{DOC}\nUnavailable: {failure}")
    objective = made.__signature__.parameters["objective"].default  # type: ignore[attr-defined]
    objective.help = objective_help()
    return made
