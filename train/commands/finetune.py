"""`sp-train finetune`: its options generated from FinetuneConfig (run_options.py)."""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any

import typer
from smartpretrain.train.commands.common import (
    check_tensorboard,
    clear_errors,
    is_main_process,
    refuse_used_out,
    resumed_config,
    run_output_parameters,
)
from smartpretrain.train.commands.run_options import config_option, layered, run_command
from smartpretrain.train.runtime.options import OptionError
from smartpretrain.train.tasks.configs import FinetuneConfig

DOC = """Fine-tune a backbone with its own supervised loss on downstream samples (or train it from scratch). Every
option can also come from --config FILE."""


def fixed_parameters() -> list[inspect.Parameter]:
    keyword = inspect.Parameter.KEYWORD_ONLY
    return [
        config_option(),
        inspect.Parameter("resume", keyword, annotation=Path | None, default=typer.Option(
            None, help="Continue a fine-tuning run in its folder, with its stored options (as pretrain --resume).")),
        *run_output_parameters(),
    ]


def new_config(file: Path | None, given: dict[str, Any]) -> FinetuneConfig:
    """The config of a new run: defaults < --config < flags; with --init, the model and its options are the
    encoder file's (the run's --model-option values on top; another --model is refused, naming both)."""
    values = layered(FinetuneConfig, file, given, FinetuneConfig.options())
    if values.get("init") is not None:
        from smartpretrain.train.tasks.encoder_file import read_encoder

        with clear_errors():
            encoder = read_encoder(values["init"])
        if values.get("model") is not None and values["model"] != encoder["model"]:
            raise typer.BadParameter(f"{values['model']}, but --init {values['init']} holds a {encoder['model']} "
                                     f"encoder: give --model {encoder['model']}, or leave --model out to take the "
                                     f"encoder's", param_hint="--model")
        values["model"] = str(encoder["model"])
        values["model_options"] = {**encoder.get("model_options", {}), **(values.get("model_options") or {})}
    try:
        return FinetuneConfig.from_options(values, str(file) if file else "options")
    except OptionError as exc:
        raise typer.BadParameter(str(exc), param_hint="--config" if file else None) from exc


def run(*, config: Path | None, resume: Path | None, progress: bool, tensorboard: bool | None,
        given: dict[str, Any]) -> None:
    from smartpretrain.train.tasks.finetune import finetune

    to_tensorboard = check_tensorboard(tensorboard)
    if resume is not None:
        if config is not None:
            raise typer.BadParameter("--resume continues a run with its stored config; --config starts a new one",
                                     param_hint="--config")
        run_config = resumed_config(FinetuneConfig, resume, given)
    else:
        if "shards" not in given and config is None:
            raise typer.BadParameter("give at least one --shards", param_hint="--shards")
        run_config = new_config(config, given)
    with clear_errors():
        if resume is None:
            refuse_used_out(run_config.out)
        summary = finetune(run_config, resume=resume, progress=progress, tensorboard=to_tensorboard)
    if is_main_process():
        typer.echo(json.dumps(summary, indent=2))


def command() -> Any:
    return run_command(FinetuneConfig, run, fixed_parameters(), DOC)
