"""`sp-train export-encoder`: the pre-trained encoder of a run, as its objective exports it, into an encoder file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from smartpretrain.train.commands.common import clear_errors
from smartpretrain.train.runtime.options import OptionError


def export_encoder(
    run: Annotated[Path, typer.Argument(help="A pre-training run folder or one of its checkpoint files.")],
    out: Annotated[Path, typer.Option(help="Where to write the encoder weights.")] = Path("encoder.pt"),
    branch: Annotated[str, typer.Option(
        help="momentum (the official code's choice), online, or auto: momentum unless the EMA still holds more "
        "than half of its random initialisation (short runs), then online.")] = "auto",
) -> None:
    """Write the pre-trained encoder weights (a plain state dict + what model they belong to) for fine-tuning."""
    from smartpretrain.train.tasks.encoder_file import write_encoder
    from smartpretrain.train.tasks.export import exported

    with clear_errors():
        try:
            payload, export = exported(run, branch)
        except OptionError:
            raise
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--branch") from exc
        path = write_encoder(payload, out)
    typer.echo(f"wrote {path}: {export.note}")
    if export.warning:
        typer.echo(f"warning: {export.warning}", err=True)
