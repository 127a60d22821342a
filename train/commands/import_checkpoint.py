"""`sp-train import-checkpoint`: an official checkpoint of a family as a run folder (tasks/import_checkpoint.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from smartpretrain.train.commands.common import clear_errors


def _import_formats() -> list[str]:
    from smartpretrain.train.tasks.import_checkpoint import formats

    return formats()


def import_checkpoint(
    checkpoint: Annotated[Path, typer.Argument(help="An official checkpoint: Lightning (.ckpt) or a bare state dict.")],
    format_: Annotated[str, typer.Option(
        "--format", help="Whose checkpoint: one of the families with an official.py ("
        + ", ".join(_import_formats()) + ").")],
    out: Annotated[Path, typer.Option(help="Run folder to write (new or empty).")],
    model: Annotated[str | None, typer.Option(help="A preset of that family (default: the format's).")] = None,
) -> None:
    """Import an official checkpoint as a run folder that `eval`, `predict` and `finetune --init` take (the model
    built with parity=official; tensors only, never pickled objects)."""
    from smartpretrain.train.tasks.import_checkpoint import ImportCheckpointError
    from smartpretrain.train.tasks.import_checkpoint import import_checkpoint as run_import

    with clear_errors():
        try:
            report = run_import(format_, checkpoint, out, model=model)
        except ImportCheckpointError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
    fresh = (f"; {len(report.fresh)} decoder tensors not in it, left at their initialisation (fine-tune before "
             f"evaluating)" if report.fresh else "")
    typer.echo(f"wrote {report.run}: {report.model} with {report.loaded} tensors of {checkpoint}{fresh}")
