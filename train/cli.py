"""`sp-train`: pre-train a backbone with SmartPretrain, export its encoder, fine-tune, evaluate, predict."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False)

ModelOptions = Annotated[list[str] | None, typer.Option(
    "--model-option", help="Backbone constructor option KEY=VALUE, repeatable (e.g. lane_spacing_m=5, dropout=0.0); "
    "values are read as JSON when they parse, else as strings.")]


def _is_main_process() -> bool:
    """Rank 0 under torchrun (or a plain single process): the one that prints."""
    return os.environ.get("RANK", "0") == "0"


def parse_model_options(items: list[str] | None) -> dict:
    """["lane_spacing_m=5", "name=x"] → {"lane_spacing_m": 5, "name": "x"}."""
    options = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"{item!r} is not KEY=VALUE", param_hint="--model-option")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options

Shards = Annotated[list[str], typer.Option(
    "--shards", help="Shard set: a folder (searched for manifest.json), a manifest path or an http(s)/s3/gs URL. "
    "Repeat to mix several sets (all shuffled together).")]


@app.command()
def pretrain(
    shards: Shards = None,
    out: Annotated[Path, typer.Option(help="Run folder (config, environment, metrics.csv, checkpoints).")] = Path(
        "runs/pretrain"),
    model: Annotated[str, typer.Option(help="Backbone preset, e.g. hivt64, hivt128.")] = "hivt64",
    model_option: ModelOptions = None,
    history_steps: Annotated[int | None, typer.Option(
        help="Window length H in steps (default: the model preset's, HiVT 20).")] = None,
    weight: Annotated[list[float] | None, typer.Option(
        help="One weight per --shards (share of each epoch's samples); default: mix by size.")] = None,
    epochs: Annotated[int, typer.Option(help="Epochs over the mixed shards (the paper: 128).")] = 128,
    max_steps: Annotated[int | None, typer.Option(help="Cap the run at this many steps (schedules span it).")] = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per step per process.")] = 32,
    lr: Annotated[float, typer.Option(help="AdamW peak learning rate.")] = 5e-4,
    weight_decay: Annotated[float, typer.Option(help="AdamW weight decay (not on norms, biases, embeddings).")] = 1e-4,
    warmup_steps: Annotated[int | None, typer.Option(help="Linear warm-up steps (default 5% of the run).")] = None,
    tau: Annotated[float, typer.Option(help="TCL temperature (0.07 as the official code).")] = 0.07,
    lam: Annotated[float, typer.Option(help="Weight of the reconstruction loss: L = L_TCL + lam * L_TRL.")] = 1.0,
    tcl: Annotated[bool, typer.Option("--tcl/--no-tcl", help="Contrastive loss (ablation: --no-tcl).")] = True,
    trl: Annotated[bool, typer.Option("--trl/--no-trl", help="Trajectory reconstruction loss (--no-trl).")] = True,
    recon_loss: Annotated[str, typer.Option(help="Reconstruction loss: l1 (paper) or smooth_l1.")] = "l1",
    base_momentum: Annotated[float, typer.Option(help="EMA momentum at step 0 (cosine to 1.0).")] = 0.996,
    unordered: Annotated[bool, typer.Option(help="Allow t' before t (default: t' later).")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the shard order, the window draws and the weights.")] = 0,
    workers: Annotated[int, typer.Option(help="DataLoader worker processes per rank.")] = 2,
    shuffle_buffer: Annotated[int, typer.Option(help="Samples shuffled together within the epoch order.")] = 64,
    skip_corrupt: Annotated[bool, typer.Option(help="Skip and count corrupt samples.")] = False,
    checkpoint_every: Annotated[int, typer.Option(help="Checkpoint every N steps (and at the end).")] = 500,
    log_every: Annotated[int, typer.Option(help="Log a metrics row every N steps.")] = 10,
    device: Annotated[str, typer.Option(help="auto (GPU if any), cpu or cuda.")] = "auto",
    resume: Annotated[Path | None, typer.Option(
        help="Continue a run: its folder (last checkpoint) or a checkpoint file. Its stored config is used; "
        "other options are ignored.")] = None,
    stop_after_steps: Annotated[int | None, typer.Option(
        help="Leave after N steps with a checkpoint (schedules unchanged; --resume goes on).")] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm progress bar.")] = True,
) -> None:
    """Pre-train a backbone on window pairs of the mixed shard sets with TCL + TRL (online and momentum branches).

    Under torchrun (`torchrun --nproc-per-node 8 -m smartpretrain.train.cli pretrain ...`, or `make pretrain
    GPUS=8`) every process is one DDP rank; --batch-size is per rank.
    """
    from .pretrain import PretrainConfig
    from .pretrain import pretrain as run_pretrain

    if resume is not None:
        run_dir = resume if resume.is_dir() else resume.parent.parent
        config = PretrainConfig.from_run(run_dir)
    else:
        if not shards:
            raise typer.BadParameter("give at least one --shards", param_hint="--shards")
        if recon_loss not in ("l1", "smooth_l1"):
            raise typer.BadParameter("l1 or smooth_l1", param_hint="--recon-loss")
        if weight and len(weight) != len(shards):
            raise typer.BadParameter(f"{len(weight)} weights for {len(shards)} --shards", param_hint="--weight")
        config = PretrainConfig(
            shards=list(shards), out=str(out), model=model, history_steps=history_steps,
            weights=list(weight) if weight else None, epochs=epochs, max_steps=max_steps, batch_size=batch_size,
            lr=lr, weight_decay=weight_decay, warmup_steps=warmup_steps, tau=tau, lam=lam, tcl=tcl, trl=trl,
            recon_loss=recon_loss, base_momentum=base_momentum, ordered=not unordered, seed=seed, workers=workers,
            shuffle_buffer=shuffle_buffer, skip_corrupt=skip_corrupt, checkpoint_every=checkpoint_every,
            log_every=log_every, device=device, model_options=parse_model_options(model_option))
        if (Path(config.out) / "config.json").exists():
            raise typer.BadParameter(f"{config.out} already holds a run; use --resume {config.out} or another --out",
                                     param_hint="--out")
    summary = run_pretrain(config, resume=resume, stop_after_steps=stop_after_steps, progress=progress)
    if _is_main_process():
        typer.echo(json.dumps(summary, indent=2))


@app.command("export-encoder")
def export_encoder(
    run: Annotated[Path, typer.Argument(help="A pre-training run folder or one of its checkpoint files.")],
    out: Annotated[Path, typer.Option(help="Where to write the encoder weights.")] = Path("encoder.pt"),
    branch: Annotated[str, typer.Option(
        help="momentum (the official code's choice), online, or auto: momentum unless the EMA still holds more "
        "than half of its random initialisation (short runs), then online.")] = "auto",
) -> None:
    """Write the pre-trained encoder weights (a plain state dict + what model they belong to) for fine-tuning."""
    from .export import export_encoder as do_export
    from .export import read_encoder

    path = do_export(run, out, branch)
    payload = read_encoder(path)
    weight = payload["ema_init_weight"]
    typer.echo(f"wrote {path}: {payload['branch']} encoder of step {payload['step']} (the momentum encoder still "
               f"holds {weight:.0%} of its initialisation)")
    if payload["branch"] == "momentum" and weight > 0.5:
        typer.echo("warning: that momentum encoder is mostly random; train longer or export --branch online", err=True)


@app.command()
def finetune(
    shards: Shards = None,
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path("runs/finetune"),
    model: Annotated[str, typer.Option(help="Backbone preset (the encoder file's, when --init).")] = "hivt64",
    model_option: ModelOptions = None,
    init: Annotated[Path | None, typer.Option(
        help="Encoder weights from `sp-train export-encoder`; without it the model trains from scratch.")] = None,
    history_steps: Annotated[int | None, typer.Option(
        help="History steps (default: the encoder file's, else the preset's).")] = None,
    future_steps: Annotated[int | None, typer.Option(
        help="Predicted steps (default: the data's steps after the current step: AV1 30, AV2 60, WOMD 80).")] = None,
    epochs: Annotated[int, typer.Option(help="Epochs (HiVT's recipe: 64).")] = 64,
    max_steps: Annotated[int | None, typer.Option(help="Cap the run at this many steps (schedules span it).")] = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per step per process.")] = 32,
    lr: Annotated[float, typer.Option(help="AdamW peak learning rate (HiVT: 5e-4).")] = 5e-4,
    weight_decay: Annotated[float, typer.Option(help="AdamW weight decay (HiVT: 1e-4).")] = 1e-4,
    warmup_steps: Annotated[int, typer.Option(help="Linear warm-up steps (HiVT: none).")] = 0,
    seed: Annotated[int, typer.Option(help="Seed of the shard order and the initialisation.")] = 0,
    workers: Annotated[int, typer.Option(help="DataLoader worker processes per rank.")] = 2,
    skip_corrupt: Annotated[bool, typer.Option(help="Skip and count corrupt samples.")] = False,
    checkpoint_every: Annotated[int, typer.Option(help="Checkpoint every N steps (and at the end).")] = 500,
    log_every: Annotated[int, typer.Option(help="Log a metrics row every N steps.")] = 10,
    device: Annotated[str, typer.Option(help="auto (GPU if any), cpu or cuda.")] = "auto",
    resume: Annotated[Path | None, typer.Option(help="Continue a fine-tuning run (its folder).")] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm progress bar.")] = True,
) -> None:
    """Fine-tune a backbone with its own supervised loss on downstream samples (or train it from scratch)."""
    from .export import read_encoder
    from .finetune import FinetuneConfig
    from .finetune import finetune as run_finetune

    if resume is not None:
        config = FinetuneConfig.from_run(resume)
    else:
        if not shards:
            raise typer.BadParameter("give at least one --shards", param_hint="--shards")
        options = parse_model_options(model_option)
        if init is not None:
            encoder = read_encoder(init)
            model = str(encoder["model"])
            options = {**encoder.get("model_options", {}), **options}
        config = FinetuneConfig(
            shards=list(shards), out=str(out), model=model, init=str(init) if init else None,
            history_steps=history_steps, future_steps=future_steps, epochs=epochs, max_steps=max_steps,
            batch_size=batch_size, lr=lr, weight_decay=weight_decay, warmup_steps=warmup_steps, seed=seed,
            workers=workers, skip_corrupt=skip_corrupt, checkpoint_every=checkpoint_every, log_every=log_every,
            device=device, model_options=options)
        if (Path(config.out) / "config.json").exists():
            raise typer.BadParameter(f"{config.out} already holds a run; use --resume {config.out} or another --out",
                                     param_hint="--out")
    summary = run_finetune(config, resume=resume, progress=progress)
    if _is_main_process():
        typer.echo(json.dumps(summary, indent=2))


@app.command("eval")
def eval_command(
    runs: Annotated[list[Path], typer.Argument(help="Fine-tuning run folder(s); each one's last checkpoint.")],
    shards: Shards = None,
    out: Annotated[Path | None, typer.Option(help="Also write the results as JSON here.")] = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per forward pass.")] = 32,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm progress bar.")] = True,
) -> None:
    """minADE, minFDE, MR (2 m) and brier-minFDE for K = 6 and K = 1 on each --shards set (best mode by endpoint).

    Several runs give one comparison table (e.g. pre-trained vs from scratch).
    """
    from .evaluate import evaluate, format_table

    if not shards:
        raise typer.BadParameter("give at least one --shards", param_hint="--shards")
    results = {str(run): evaluate(run, list(shards), batch_size=batch_size, device=device, progress=progress)
               for run in runs}
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2) + "\n")
    typer.echo(format_table(results))


@app.command()
def predict(
    run: Annotated[Path, typer.Argument(help="A fine-tuning run folder.")],
    shards: Shards = None,
    out: Annotated[Path, typer.Option(help="Parquet of predictions (map frame).")] = Path("predictions.parquet"),
    png_dir: Annotated[Path | None, typer.Option(help="Write PNGs of predictions vs ground truth here.")] = None,
    scenario: Annotated[list[str] | None, typer.Option(help="Scenario ids to draw (repeatable).")] = None,
    png_limit: Annotated[int, typer.Option(help="Without --scenario: draw the first N scenarios.")] = 4,
    batch_size: Annotated[int, typer.Option(help="Scenarios per forward pass.")] = 32,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
) -> None:
    """Predict the scored agents of every scenario: K modes with probabilities, to parquet (+ PNGs)."""
    from .evaluate import predict as run_predict

    if not shards:
        raise typer.BadParameter("give at least one --shards", param_hint="--shards")
    counts = run_predict(run, list(shards), out, batch_size=batch_size, device=device, png_dir=png_dir,
                         scenario_ids=list(scenario or ()), png_limit=png_limit)
    typer.echo(f"wrote {out}: {counts['agents']} agents, {counts['rows']} rows; {counts['pngs']} PNGs")


@app.command("show-reconstruction")
def show_reconstruction(
    run: Annotated[Path, typer.Argument(help="A pre-training run folder.")],
    scenario: Annotated[str | None, typer.Option(help="Scenario id to draw (default: the first one).")] = None,
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("reconstruction.png"),
    shards: Annotated[list[str] | None, typer.Option(
        "--shards", help="Where to find the scenario (default: the run's own shard sets).")] = None,
) -> None:
    """Draw window t, the true window t' and its reconstruction from window t (the run's epoch-0 pair)."""
    from .pretrain import PretrainConfig
    from .show_reconstruction import draw, find_scenario, reconstruction_pair

    sources = list(shards) if shards else PretrainConfig.from_run(run).shards
    pair, recon, truth = reconstruction_pair(run, find_scenario(sources, scenario, history=None if scenario else
                                                                PretrainConfig.from_run(run).backbone().history_steps))
    error = float(np.linalg.norm(recon - truth, axis=-1).mean())
    typer.echo(f"wrote {draw(pair, recon, out)} ({len(recon)} agents, mean reconstruction error {error:.2f} m)")


if __name__ == "__main__":
    app()
