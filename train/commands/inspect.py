"""`sp-train probe` and `show-reconstruction`: what a pre-trained encoder learned, without fine-tuning it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from smartpretrain.train.commands.common import ModelOptions, Shards, clear_errors, model_options_of, require_shards
from smartpretrain.train.tasks.configs import DEFAULT_PROBE_BATCH, DEFAULT_PROBE_SCENARIOS


def probe(
    run: Annotated[Path | None, typer.Argument(
        help="A pre-training run folder, one of its checkpoint files, or an encoder file from export-encoder; "
        "omit it (and give --model) to probe a randomly initialised backbone, the baseline.")] = None,
    shards: Shards = None,
    model: Annotated[str | None, typer.Option(help="Backbone preset for the random baseline (no RUN).")] = None,
    model_option: ModelOptions = None,
    branch: Annotated[str, typer.Option(
        help="Which encoder of a pre-training run: momentum, online or auto (as export-encoder).")] = "auto",
    scenarios: Annotated[int, typer.Option(
        help="Held-out scenarios read (the first ones of --shards, in stream order).")] = DEFAULT_PROBE_SCENARIOS,
    batch_size: Annotated[int, typer.Option(
        help="Scenarios per retrieval batch: its windows t' are the candidates, so it sets chance.")]
        = DEFAULT_PROBE_BATCH,
    seed: Annotated[int, typer.Option(help="Seed of the random baseline's weights.")] = 0,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    out: Annotated[Path | None, typer.Option(help="Also write the values as JSON here.")] = None,
) -> None:
    """Probe a frozen encoder on held-out shards, in seconds and without fine-tuning: cross-window retrieval
    (top-1/top-5 beside chance), a ridge probe of the displacement at +1/+2/+3 s against constant velocity, and
    embedding health (effective rank, mean pairwise cosine: collapse shows there)."""
    from smartpretrain.train.probe.heldout import HeldOutSet
    from smartpretrain.train.probe.probes import run_probes
    from smartpretrain.train.probe.report import format_probes
    from smartpretrain.train.probe.source import probe_backbone

    sets = require_shards(shards, " (held-out shards)")
    if scenarios < 2:
        raise typer.BadParameter("the probes need at least 2 scenarios", param_hint="--scenarios")
    if run is None and model is None:
        raise typer.BadParameter("give RUN (a run, checkpoint or encoder file) or --model for a random baseline",
                                 param_hint="RUN")
    with clear_errors():
        try:
            backbone, what = probe_backbone(run, model=model, model_options=model_options_of(model_option),
                                            branch=branch, seed=seed)
        except ValueError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
        heldout = HeldOutSet.load(sets, backbone.history_steps, limit=scenarios)
        values = run_probes(backbone.to(device), heldout, device, batch_size)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"what": what, **values}, indent=2) + "\n")
    typer.echo(format_probes(values, what, heldout, batch_size))


def show_reconstruction(
    run: Annotated[Path, typer.Argument(help="A pre-training run folder.")],
    scenario: Annotated[str | None, typer.Option(help="Scenario id to draw (default: the first one).")] = None,
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("reconstruction.png"),
    shards: Annotated[list[str] | None, typer.Option(
        "--shards", help="Where to find the scenario (default: the run's own shard sets).")] = None,
) -> None:
    """Draw window t, the true window t' and its reconstruction from window t (the run's epoch-0 pair)."""
    from smartpretrain.train.plots.reconstruction import draw, find_scenario, reconstruction_pair
    from smartpretrain.train.tasks.configs import PretrainConfig

    with clear_errors():
        config = PretrainConfig.from_run(run)
    sources = list(shards) if shards else config.shards
    try:
        pair, recon, truth = reconstruction_pair(run, find_scenario(
            sources, scenario, history=None if scenario else config.backbone().history_steps))
    except ValueError as exc:  # a run without a reconstruction (MAE, --no-trl) or a scenario without a pair
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    error = float(np.linalg.norm(recon - truth, axis=-1).mean())
    typer.echo(f"wrote {draw(pair, recon, out)} ({len(recon)} agents, mean reconstruction error {error:.2f} m)")
