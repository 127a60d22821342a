"""What the `sp-train` commands share: one-line errors, the main-process check, the options several commands take."""

from __future__ import annotations

import inspect
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from smartpretrain.train.runtime.options import OptionError
from smartpretrain.train.runtime.run_config import SHARDS_HELP, RunConfig, parse_model_options
from smartpretrain.train.tasks.scoring import SCORED_SETS


def run_output_parameters() -> list[inspect.Parameter]:
    """--progress and --tensorboard, the same on every training command (pretrain, finetune)."""
    keyword = inspect.Parameter.KEYWORD_ONLY
    return [
        inspect.Parameter("progress", keyword, annotation=bool, default=typer.Option(
            True, "--progress/--no-progress", help="tqdm progress bar.")),
        inspect.Parameter("tensorboard", keyword, annotation=bool | None, default=typer.Option(
            None, "--tensorboard/--no-tensorboard", show_default=False,
            help="TensorBoard event files in RUN/tensorboard/ beside metrics.csv (`tensorboard --logdir RUN`); "
            "default: on when the tensorboard package is installed.")),
    ]


def is_main_process() -> bool:
    """Rank 0 under torchrun (or a plain single process): the one that prints."""
    return os.environ.get("RANK", "0") == "0"


@contextmanager
def clear_errors() -> Iterator[None]:
    """Errors of the inputs, the run folder or the machine (a corrupt shard without --skip-corrupt, an --out that
    cannot be written, a damaged checkpoint, a full disk, a plug-in that cannot be loaded) as one line naming the
    path and the reason, exit 1: their messages say everything, a traceback would only bury them. Errors of the
    code keep their traceback."""
    from smartpretrain.schema.plugins import PluginError
    from smartpretrain.train.runtime.batches import DATA_ERRORS
    from smartpretrain.train.runtime.nonfinite import NonFiniteStop
    from smartpretrain.train.runtime.objective_plugin import UnsupportedBackbone
    from smartpretrain.train.runtime.run_folder import RunFolderError
    from smartpretrain.train.runtime.trainer import TrainingError
    from smartpretrain.train.tasks.evaluate import EvaluationError

    try:
        yield
    except (*DATA_ERRORS, RunFolderError, TrainingError, NonFiniteStop, EvaluationError, UnsupportedBackbone,
            OptionError, PluginError, OSError) as exc:
        rank = os.environ.get("RANK")
        where = f"rank {rank}: " if rank is not None and int(os.environ.get("WORLD_SIZE", "1")) > 1 else ""
        typer.echo(f"error: {where}{exc}", err=True)
        raise typer.Exit(1) from exc


def resumed_config(config_class: type[RunConfig], resume: Path, given: Mapping[str, Any]) -> RunConfig:
    """The config of `--resume RUN` with the options given on the command line on top of the run's config.json:
    pretrain() / finetune() refuse those that differ from the run's but may not change (resume_check.py). The run
    is continued in RUN, the folder given, whatever its config.json's `out` says; another --out is refused."""
    from smartpretrain.train.runtime.run_folder import RunFolder, run_folder_of

    folder = run_folder_of(resume)
    if "out" in given and Path(given["out"]).resolve() != folder.resolve():
        raise typer.BadParameter(f"a resumed run is continued in its own folder ({folder}); leave --out out",
                                 param_hint="--out")
    with clear_errors():
        stored = RunFolder(folder).read_config()
        return config_class.from_options({**stored, **given, "out": str(folder)}, where=str(folder / "config.json"),
                                         strict=False)


def refuse_used_out(out: str) -> None:
    """A new run may not reuse a folder whose run has checkpoints; one without (it stopped before its first
    checkpoint) is started again in place by the loop, which says so. Checks that --out can be written, first."""
    from smartpretrain.train.runtime.run_folder import RunFolder

    folder = RunFolder(out)
    if folder.has_checkpoint():
        raise typer.BadParameter(f"{out} already holds a run; use --resume {out} or another --out",
                                 param_hint="--out")
    folder.prepare()


def model_options_of(items: list[str] | None) -> dict:
    """--model-option KEY=VALUE items as a dict (a bad item is a usage error naming it)."""
    try:
        return parse_model_options(items)
    except OptionError as exc:
        raise typer.BadParameter(str(exc).removeprefix("--model-option: "), param_hint="--model-option") from exc


def check_tensorboard(requested: bool | None) -> bool:
    """--tensorboard without the package is refused before any work."""
    from smartpretrain.train.runtime.metrics_sink import TensorBoardMissing, wants_tensorboard

    try:
        return wants_tensorboard(requested)
    except TensorBoardMissing as exc:
        raise typer.BadParameter(str(exc), param_hint="--tensorboard") from exc


def check_scored_set(scored: str) -> str:
    if scored not in SCORED_SETS:
        raise typer.BadParameter(f"must be one of {', '.join(SCORED_SETS)}, got {scored!r}", param_hint="--scored")
    return scored


def require_shards(shards: list[str] | None, what: str = "") -> list[str]:
    if not shards:
        raise typer.BadParameter(f"give at least one --shards{what}", param_hint="--shards")
    return list(shards)


Shards = Annotated[list[str] | None, typer.Option("--shards", help=SHARDS_HELP)]
ModelOptions = Annotated[list[str] | None, typer.Option(
    "--model-option", help="Backbone constructor option KEY=VALUE, repeatable (e.g. lane_spacing_m=5, dropout=0.0); "
    "values are read as JSON when they parse, else as strings.")]
ScoredSet = Annotated[str, typer.Option(
    help=f"Agents to score, one of {', '.join(SCORED_SETS)}: 'benchmark' = each leaderboard's (AV1 AGENT, AV2 "
    "focal track, WOMD tracks_to_predict); 'multi-agent' adds AV2's scored tracks.")]
Progress = Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm progress bar.")]
