"""`sp-train`: pre-train a backbone with SmartPretrain, export its encoder, fine-tune, evaluate, predict."""

from __future__ import annotations

import typer
from smartpretrain.schema.cli_help import finish
from smartpretrain.train.commands import finetune as finetune_command
from smartpretrain.train.commands import pretrain as pretrain_command
from smartpretrain.train.commands.evaluate import evaluate_runs, predict
from smartpretrain.train.commands.export import export_encoder
from smartpretrain.train.commands.import_checkpoint import import_checkpoint
from smartpretrain.train.commands.inspect import probe, show_reconstruction
from smartpretrain.train.commands.models import models
from smartpretrain.train.commands.panels import PanelCommand

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False, rich_markup_mode=None)

# The run commands' options are generated from the run configs and the registered objectives, shown by concern.
app.command("pretrain", cls=PanelCommand)(pretrain_command.command())
app.command("models")(models)
app.command("export-encoder")(export_encoder)
app.command("finetune", cls=PanelCommand)(finetune_command.command())
app.command("eval")(evaluate_runs)
app.command("probe")(probe)
app.command("predict")(predict)
app.command("show-reconstruction")(show_reconstruction)
app.command("import-checkpoint")(import_checkpoint)


finish(app)  # plain usage lines, flags without a type, --version

if __name__ == "__main__":
    app()
