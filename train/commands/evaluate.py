"""`sp-train eval` and `sp-train predict`: a fine-tuned run's metrics on shard sets, and its predictions."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from smartpretrain.train.commands.common import (
    Progress,
    ScoredSet,
    Shards,
    check_scored_set,
    check_tensorboard,
    clear_errors,
    require_shards,
)
from smartpretrain.train.tasks.scoring import DEFAULT_SCORED_SET


def evaluate_runs(
    runs: Annotated[list[Path] | None, typer.Argument(
        help="Fine-tuning run folder(s); each one's last checkpoint.", show_default=False)] = None,
    shards: Shards = None,
    out: Annotated[Path | None, typer.Option(help="Also write the results as JSON here.")] = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per forward pass.")] = 32,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    progress: Progress = True,
    scored: ScoredSet = DEFAULT_SCORED_SET,
    tensorboard: Annotated[bool | None, typer.Option(
        "--tensorboard/--no-tensorboard", show_default=False,
        help="Also write each run's results as TensorBoard scalars in RUN/tensorboard/eval/, at its last step; "
        "default: on when the tensorboard package is installed.")] = None,
    constant_velocity: Annotated[bool, typer.Option(
        "--constant-velocity", help="Add a constant-velocity row (no learning: every agent keeps the velocity of "
        "its last two observed steps), scored on the same agents at each dataset's benchmark horizon, reading the "
        "first run's history steps (without runs: every step up to the current one).")] = False,
) -> None:
    """minADE, minFDE, MR (2 m) and brier-minFDE for K = 6 and K = 1 on each --shards set (best mode by endpoint).

    Scores exactly each leaderboard's agents (AV1 AGENT, AV2 focal track, WOMD tracks_to_predict) unless
    --scored multi-agent. Several runs give one comparison table (e.g. pre-trained vs from scratch);
    --constant-velocity adds the no-learning floor to it (or is the whole table, without runs).
    """
    from smartpretrain.train.tasks.evaluate import evaluate, format_table

    runs = list(runs or ())
    sets = require_shards(shards)
    check_scored_set(scored)
    if not runs and not constant_velocity:
        raise typer.BadParameter("give at least one run folder, or --constant-velocity", param_hint="RUNS")
    to_tensorboard = check_tensorboard(tensorboard) and bool(runs)
    with clear_errors():
        results = {str(run): evaluate(run, sets, batch_size=batch_size, device=device, progress=progress,
                                      scored=scored) for run in runs}
        if constant_velocity:
            from smartpretrain.train.tasks.constant_velocity import CONSTANT_VELOCITY, evaluate_like_run

            results[CONSTANT_VELOCITY] = evaluate_like_run(runs[0] if runs else None, sets, scored=scored,
                                                           progress=progress)
        if to_tensorboard:
            from smartpretrain.train.runtime.metrics_sink import log_evaluation

            for run in runs:
                log_evaluation(run, results[str(run)])
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2) + "\n")
    typer.echo(format_table(results))


def predict(
    run: Annotated[Path, typer.Argument(help="A fine-tuning run folder.")],
    shards: Shards = None,
    out: Annotated[Path, typer.Option(help="Parquet of predictions (map frame).")] = Path("predictions.parquet"),
    png_dir: Annotated[Path | None, typer.Option(help="Write PNGs of predictions vs ground truth here.")] = None,
    scenario: Annotated[list[str] | None, typer.Option(help="Scenario ids to draw (repeatable).")] = None,
    png_limit: Annotated[int, typer.Option(help="Without --scenario: draw the first N scenarios.")] = 4,
    png_min_speed: Annotated[float, typer.Option(
        help="Without --scenario: draw only scenarios with a scored agent this fast (m/s) at the current step.")] = 0.0,
    batch_size: Annotated[int, typer.Option(help="Scenarios per forward pass.")] = 32,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    scored: ScoredSet = DEFAULT_SCORED_SET,
) -> None:
    """Predict the scored agents of every scenario: K modes with probabilities, to parquet (+ PNGs)."""
    from smartpretrain.train.tasks.evaluate import predict as run_predict

    sets = require_shards(shards)
    check_scored_set(scored)
    with clear_errors():
        counts = run_predict(run, sets, out, batch_size=batch_size, device=device, png_dir=png_dir,
                             scenario_ids=list(scenario or ()), png_limit=png_limit, scored=scored,
                             png_min_speed=png_min_speed)
    typer.echo(f"wrote {out}: {counts['agents']} agents, {counts['rows']} rows; {counts['pngs']} PNGs")
