"""`sp-train`: pre-train a backbone with SmartPretrain, export its encoder, fine-tune, evaluate, predict."""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from smartpretrain.schema.cli_help import finish
from smartpretrain.train.tasks.configs import FinetuneConfig, PretrainConfig
from smartpretrain.train.tasks.scoring import DEFAULT_SCORED_SET, SCORED_SETS

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False, rich_markup_mode=None)


def _defaults(config: type) -> dict:
    """A run config's field defaults by name: the CLI's defaults are the configs' own, written once."""
    return {f.name: f.default for f in dataclasses.fields(config) if f.default is not dataclasses.MISSING}


PRETRAIN = _defaults(PretrainConfig)
FINETUNE = _defaults(FinetuneConfig)

ModelOptions = Annotated[list[str] | None, typer.Option(
    "--model-option", help="Backbone constructor option KEY=VALUE, repeatable (e.g. lane_spacing_m=5, dropout=0.0); "
    "values are read as JSON when they parse, else as strings.")]


def _is_main_process() -> bool:
    """Rank 0 under torchrun (or a plain single process): the one that prints."""
    return os.environ.get("RANK", "0") == "0"


@contextmanager
def clear_errors() -> Iterator[None]:
    """Errors of the inputs, the run folder or the machine (a corrupt shard without --skip-corrupt, an --out that
    cannot be written, a damaged checkpoint, a full disk) as one line naming the path and the reason, exit 1:
    their messages say everything, a traceback would only bury them. Errors of the code keep their traceback."""
    from smartpretrain.train.mae.model import UnsupportedBackbone
    from smartpretrain.train.runtime.loop import DATA_ERRORS, TrainingError
    from smartpretrain.train.runtime.run_folder import RunFolderError

    try:
        yield
    except (*DATA_ERRORS, RunFolderError, TrainingError, UnsupportedBackbone, OSError) as exc:
        rank = os.environ.get("RANK")
        where = f"rank {rank}: " if rank is not None and int(os.environ.get("WORLD_SIZE", "1")) > 1 else ""
        typer.echo(f"error: {where}{exc}", err=True)
        raise typer.Exit(1) from exc


def _refuse_used_out(out: str) -> None:
    """A new run may not reuse a folder whose run has checkpoints; one without (it stopped before its first
    checkpoint) is started again in place by the loop, which says so. Checks that --out can be written, first."""
    from smartpretrain.train.runtime.run_folder import RunFolder

    folder = RunFolder(out)
    if folder.has_checkpoint():
        raise typer.BadParameter(f"{out} already holds a run; use --resume {out} or another --out",
                                 param_hint="--out")
    folder.prepare()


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

# Schedule options: unset, they come from the model's registered recipe for the command (`sp-train models`).
EpochsOpt = Annotated[int | None, typer.Option(help="Epochs over the shards (default: the model's recipe).")]
LrOpt = Annotated[float | None, typer.Option(help="AdamW peak learning rate (default: the model's recipe).")]
WeightDecayOpt = Annotated[float | None, typer.Option(
    help="AdamW weight decay, never on norms, biases, embeddings (default: the model's recipe).")]
WarmupStepsOpt = Annotated[int | None, typer.Option(help="Linear warm-up steps (overrides --warmup-epochs).")]
WarmupEpochsOpt = Annotated[float | None, typer.Option(
    help="Warm-up length in epochs (default: the recipe's; its default is 5% of the run).")]
WarmupStartLrOpt = Annotated[float | None, typer.Option(help="Learning rate at the first warm-up step.")]
FinalLrOpt = Annotated[float | None, typer.Option(help="Learning rate the cosine ends at.")]
FinalWeightDecayOpt = Annotated[float | None, typer.Option(
    help="Ramp the weight decay linearly to this over the run (decay group only).")]

TensorBoardOpt = Annotated[bool | None, typer.Option(
    "--tensorboard/--no-tensorboard", show_default=False,
    help="TensorBoard event files in RUN/tensorboard/ beside metrics.csv (`tensorboard --logdir RUN`); default: on "
    "when the tensorboard package is installed.")]


def check_tensorboard(requested: bool | None) -> bool:
    """--tensorboard without the package is refused before any work."""
    from smartpretrain.train.runtime.metrics_sink import TensorBoardMissing, wants_tensorboard

    try:
        return wants_tensorboard(requested)
    except TensorBoardMissing as exc:
        raise typer.BadParameter(str(exc), param_hint="--tensorboard") from exc


Shards = Annotated[list[str], typer.Option(
    "--shards", help="Shard set: a folder (searched for manifest.json), a manifest path or an http(s)/s3/gs URL. "
    "Repeat to mix several sets (all shuffled together).")]
ScoredSet = Annotated[str, typer.Option(
    help=f"Agents to score, one of {', '.join(SCORED_SETS)}: 'benchmark' = each leaderboard's (AV1 AGENT, AV2 "
    "focal track, WOMD tracks_to_predict); 'multi-agent' adds AV2's scored tracks.")]


PrecisionOpt = Annotated[str, typer.Option(
    help="auto (bf16 on a GPU that supports it, fp32 on the CPU), fp32, bf16 or fp16 (with a gradient scaler). "
    "Autocast for the forward pass; losses and normalisation statistics stay fp32; TF32 matmuls on Ampere+.")]
CompileOpt = Annotated[bool, typer.Option(
    "--compile/--no-compile", help="torch.compile the trained module (dynamic shapes; first steps compile).")]


def check_precision(precision: str) -> str:
    from smartpretrain.train.runtime.precision import PRECISIONS

    if precision not in PRECISIONS:
        raise typer.BadParameter(f"one of {', '.join(PRECISIONS)}, got {precision!r}", param_hint="--precision")
    return precision


def check_scored_set(scored: str) -> str:
    if scored not in SCORED_SETS:
        raise typer.BadParameter(f"must be one of {', '.join(SCORED_SETS)}, got {scored!r}", param_hint="--scored")
    return scored


@app.command()
def pretrain(
    shards: Shards = None,
    out: Annotated[Path, typer.Option(
        help="Run folder (config, environment, metrics.csv, checkpoints).")] = Path(PRETRAIN["out"]),
    model: Annotated[str, typer.Option(help="Backbone preset, e.g. hivt64, hivt128.")] = PRETRAIN["model"],
    model_option: ModelOptions = None,
    history_steps: Annotated[int | None, typer.Option(
        help="Window length H in steps (default: the model preset's, HiVT 20).")] = None,
    weight: Annotated[list[float] | None, typer.Option(
        help="One weight per --shards (share of each epoch's samples); default: mix by size.")] = None,
    epochs: EpochsOpt = None,
    max_steps: Annotated[int | None, typer.Option(help="Cap the run at this many steps (schedules span it).")] = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per step per process.")] = PRETRAIN["batch_size"],
    lr: LrOpt = None,
    weight_decay: WeightDecayOpt = None,
    warmup_steps: WarmupStepsOpt = None,
    warmup_epochs: WarmupEpochsOpt = None,
    warmup_start_lr: WarmupStartLrOpt = None,
    final_lr: FinalLrOpt = None,
    final_weight_decay: FinalWeightDecayOpt = None,
    tau: Annotated[float, typer.Option(help="TCL temperature (the official code's).")] = PRETRAIN["tau"],
    lam: Annotated[float, typer.Option(
        help="Weight of the reconstruction loss: L = L_TCL + lam * L_TRL.")] = PRETRAIN["lam"],
    tcl: Annotated[bool, typer.Option(
        "--tcl/--no-tcl", help="Contrastive loss (ablation: --no-tcl).")] = PRETRAIN["tcl"],
    trl: Annotated[bool, typer.Option(
        "--trl/--no-trl", help="Trajectory reconstruction loss (--no-trl).")] = PRETRAIN["trl"],
    ssl_variant: Annotated[str, typer.Option(
        help="released: as the official code (TCL negatives from the momentum branch, loss x 2 tau; SmoothL1 "
        "summed over x, y; dropout in the momentum encoder); paper: TCL as Eq. 1, TRL = L1, deterministic "
        "momentum encoder. See train/ssl/variant.py; the default is what bench/pretrain_effect.py favours."
    )] = PRETRAIN["ssl_variant"],
    recon_loss: Annotated[str | None, typer.Option(
        help="Override the variant's reconstruction loss: l1, smooth_l1 or smooth_l1_sum.")] = None,
    base_momentum: Annotated[float, typer.Option(
        help="EMA momentum at step 0 (cosine to 1.0).")] = PRETRAIN["base_momentum"],
    unordered: Annotated[bool, typer.Option(help="Allow t' before t (default: t' later).")] = False,
    pair_sampling: Annotated[str, typer.Option(
        help="How (t, t') are drawn: uniform over all valid pairs, or anchor-first (the official code: t uniform, "
        "then t' uniform after it).")] = PRETRAIN["pair_sampling"],
    objective: Annotated[str, typer.Option(
        help="smartpretrain (TCL + TRL on window pairs) or mae (the model's own masked autoencoder on whole "
        "scenarios, Forecast-MAE's; token backbones only, e.g. forecast_mae). The TCL/TRL/momentum/pair options "
        "apply to smartpretrain only, the --mae-* ones to mae only.")] = PRETRAIN["objective"],
    mae_agent_mask_ratio: Annotated[float, typer.Option(
        help="MAE: share of the agents with a future whose future is hidden (their history shown); the others "
        "show their history (official 0.5).")] = PRETRAIN["mae_agent_mask_ratio"],
    mae_lane_mask_ratio: Annotated[float, typer.Option(
        help="MAE: share of lane tokens hidden (official 0.5).")] = PRETRAIN["mae_lane_mask_ratio"],
    seed: Annotated[int, typer.Option(
        help="Seed of the shard order, the window draws and the weights.")] = PRETRAIN["seed"],
    workers: Annotated[int, typer.Option(help="DataLoader worker processes per rank.")] = PRETRAIN["workers"],
    shuffle_buffer: Annotated[int, typer.Option(
        help="Samples shuffled together within the epoch order.")] = PRETRAIN["shuffle_buffer"],
    skip_corrupt: Annotated[bool, typer.Option(help="Skip and count corrupt samples.")] = PRETRAIN["skip_corrupt"],
    checkpoint_every: Annotated[int, typer.Option(
        help="Checkpoint every N steps (and at the end).")] = PRETRAIN["checkpoint_every"],
    log_every: Annotated[int, typer.Option(help="Log a metrics row every N steps.")] = PRETRAIN["log_every"],
    device: Annotated[str, typer.Option(help="auto (GPU if any), cpu or cuda.")] = PRETRAIN["device"],
    precision: PrecisionOpt = PRETRAIN["precision"],
    compile: CompileOpt = PRETRAIN["compile"],
    resume: Annotated[Path | None, typer.Option(
        help="Continue a run: its folder (last checkpoint) or a checkpoint file. Its stored config is used; "
        "other options are ignored.")] = None,
    stop_after_steps: Annotated[int | None, typer.Option(
        help="Leave after N steps with a checkpoint (schedules unchanged; --resume goes on).")] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm progress bar.")] = True,
    tensorboard: TensorBoardOpt = None,
    probe_every: Annotated[int, typer.Option(
        help="Probe the online encoder (as `sp-train probe`) at step 0, every N steps and at the end, into "
        "metrics.csv and TensorBoard (probe/...); 0 = off.")] = PRETRAIN["probe_every"],
    probe_shards: Annotated[list[str] | None, typer.Option(
        help="Held-out shards the probes read (repeatable; not the training shards).")] = None,
    probe_scenarios: Annotated[int, typer.Option(
        help="Held-out scenarios the probes read.")] = PRETRAIN["probe_scenarios"],
) -> None:
    """Pre-train a backbone on window pairs of the mixed shard sets with TCL + TRL (online and momentum branches),
    or, with --objective mae, with the model's own masked autoencoder on whole scenarios (Forecast-MAE).

    Under torchrun (`torchrun --nproc-per-node 8 -m smartpretrain.train.cli pretrain ...`, or `make pretrain
    GPUS=8`) every process is one DDP rank; --batch-size is per rank.
    """
    from smartpretrain.train.tasks.pretrain import PretrainConfig
    from smartpretrain.train.tasks.pretrain import pretrain as run_pretrain

    to_tensorboard = check_tensorboard(tensorboard)
    if resume is not None:
        run_dir = resume if resume.is_dir() else resume.parent.parent
        with clear_errors():
            config = PretrainConfig.from_run(run_dir)
    else:
        if not shards:
            raise typer.BadParameter("give at least one --shards", param_hint="--shards")
        from smartpretrain.train.data.views import PAIR_SAMPLINGS
        from smartpretrain.train.ssl.trl import RECON_LOSSES
        from smartpretrain.train.ssl.variant import SSL_VARIANTS

        if recon_loss is not None and recon_loss not in RECON_LOSSES:
            raise typer.BadParameter(f"one of {', '.join(RECON_LOSSES)}", param_hint="--recon-loss")
        if ssl_variant not in SSL_VARIANTS:
            raise typer.BadParameter(f"one of {', '.join(SSL_VARIANTS)}", param_hint="--ssl-variant")
        if pair_sampling not in PAIR_SAMPLINGS:
            raise typer.BadParameter(f"one of {', '.join(PAIR_SAMPLINGS)}", param_hint="--pair-sampling")
        from smartpretrain.train.tasks.configs import OBJECTIVES

        if objective not in OBJECTIVES:
            raise typer.BadParameter(f"one of {', '.join(OBJECTIVES)}", param_hint="--objective")
        if weight and len(weight) != len(shards):
            raise typer.BadParameter(f"{len(weight)} weights for {len(shards)} --shards", param_hint="--weight")
        config = PretrainConfig(
            shards=list(shards), out=str(out), model=model, history_steps=history_steps,
            weights=list(weight) if weight else None, epochs=epochs, max_steps=max_steps, batch_size=batch_size,
            lr=lr, weight_decay=weight_decay, warmup_steps=warmup_steps, warmup_epochs=warmup_epochs,
            warmup_start_lr=warmup_start_lr, final_lr=final_lr, final_weight_decay=final_weight_decay, tau=tau,
            lam=lam, tcl=tcl, trl=trl, recon_loss=recon_loss, ssl_variant=ssl_variant, base_momentum=base_momentum,
            ordered=not unordered, pair_sampling=pair_sampling, seed=seed, workers=workers,
            shuffle_buffer=shuffle_buffer, skip_corrupt=skip_corrupt, checkpoint_every=checkpoint_every,
            log_every=log_every, device=device, precision=check_precision(precision), compile=compile,
            model_options=parse_model_options(model_option), objective=objective,
            mae_agent_mask_ratio=mae_agent_mask_ratio, mae_lane_mask_ratio=mae_lane_mask_ratio,
            probe_every=probe_every, probe_shards=list(probe_shards) if probe_shards else None,
            probe_scenarios=probe_scenarios)
        if probe_every and not probe_shards:
            raise typer.BadParameter("--probe-every needs --probe-shards", param_hint="--probe-shards")
    with clear_errors():
        if resume is None and config.objective == "mae":
            from smartpretrain.train.mae.model import check_backbone

            check_backbone(config.backbone(), config.model)
        if resume is None:
            _refuse_used_out(config.out)
        summary = run_pretrain(config, resume=resume, stop_after_steps=stop_after_steps, progress=progress,
                               tensorboard=to_tensorboard)
    if _is_main_process():
        typer.echo(json.dumps(summary, indent=2))


@app.command()
def models(
    presets_only: Annotated[bool, typer.Option(
        "--names", help="Only the preset names, one a line (bench/gpu_check.sh loops over them).")] = False,
) -> None:
    """The registered backbones: presets, parameter counts, and the pre-training and fine-tuning recipes that
    fill unset schedule options."""
    from smartpretrain.train.backbones import build, families, recipe
    from smartpretrain.train.backbones.registry import family_of, presets, pretrain_options

    if presets_only:
        for name in presets():
            typer.echo(name)
        return
    for family in families():
        typer.echo(f"{family}")
        for name in presets():
            if family_of(name) == family:
                count = sum(p.numel() for p in build(name).parameters())
                typer.echo(f"  {name}: {count:,} parameters")
        for kind in ("pretrain", "finetune"):
            r = recipe(family, kind)
            warmup = "5% of the run" if r.warmup_epochs is None else f"{r.warmup_epochs:g} epochs"
            decay = f"{r.weight_decay:g}" + ("" if r.final_weight_decay is None else f" -> {r.final_weight_decay:g}")
            typer.echo(f"  {kind}: {r.epochs} epochs, lr {r.lr:g} (warm-up {warmup} from {r.warmup_start_lr:g}, "
                       f"cosine to {r.final_lr:g}), weight decay {decay}" + (f"  [{r.source}]" if r.source else ""))
        if pretrain_options(family):
            typer.echo(f"  pre-trained with {json.dumps(pretrain_options(family))} (fine-tuning: the preset's)")


@app.command("export-encoder")
def export_encoder(
    run: Annotated[Path, typer.Argument(help="A pre-training run folder or one of its checkpoint files.")],
    out: Annotated[Path, typer.Option(help="Where to write the encoder weights.")] = Path("encoder.pt"),
    branch: Annotated[str, typer.Option(
        help="momentum (the official code's choice), online, or auto: momentum unless the EMA still holds more "
        "than half of its random initialisation (short runs), then online.")] = "auto",
) -> None:
    """Write the pre-trained encoder weights (a plain state dict + what model they belong to) for fine-tuning."""
    from smartpretrain.train.tasks.export import export_encoder as do_export
    from smartpretrain.train.tasks.export import read_encoder

    with clear_errors():
        try:
            path = do_export(run, out, branch)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--branch") from exc
        payload = read_encoder(path)
    weight = payload["ema_init_weight"]
    if payload.get("objective", "smartpretrain") != "smartpretrain":
        typer.echo(f"wrote {path}: {payload['objective']} encoder of step {payload['step']}")
        return
    typer.echo(f"wrote {path}: {payload['branch']} encoder of step {payload['step']} (the momentum encoder still "
               f"holds {weight:.0%} of its initialisation)")
    if payload["branch"] == "momentum" and weight > 0.5:
        typer.echo("warning: that momentum encoder is mostly random; train longer or export --branch online", err=True)


@app.command()
def finetune(
    shards: Shards = None,
    out: Annotated[Path, typer.Option(help="Run folder.")] = Path(FINETUNE["out"]),
    model: Annotated[str, typer.Option(help="Backbone preset (the encoder file's, when --init).")] = FINETUNE["model"],
    model_option: ModelOptions = None,
    init: Annotated[Path | None, typer.Option(
        help="Encoder weights from `sp-train export-encoder`; without it the model trains from scratch.")] = None,
    history_steps: Annotated[int | None, typer.Option(
        help="History steps (default: the encoder file's, else the preset's).")] = None,
    future_steps: Annotated[int | None, typer.Option(
        help="Predicted steps (default: the data's steps after the current step: AV1 30, AV2 60, WOMD 80).")] = None,
    epochs: EpochsOpt = None,
    max_steps: Annotated[int | None, typer.Option(help="Cap the run at this many steps (schedules span it).")] = None,
    batch_size: Annotated[int, typer.Option(help="Scenarios per step per process.")] = FINETUNE["batch_size"],
    lr: LrOpt = None,
    weight_decay: WeightDecayOpt = None,
    warmup_steps: WarmupStepsOpt = None,
    warmup_epochs: WarmupEpochsOpt = None,
    warmup_start_lr: WarmupStartLrOpt = None,
    final_lr: FinalLrOpt = None,
    final_weight_decay: FinalWeightDecayOpt = None,
    seed: Annotated[int, typer.Option(help="Seed of the shard order and the initialisation.")] = FINETUNE["seed"],
    workers: Annotated[int, typer.Option(help="DataLoader worker processes per rank.")] = FINETUNE["workers"],
    skip_corrupt: Annotated[bool, typer.Option(help="Skip and count corrupt samples.")] = FINETUNE["skip_corrupt"],
    checkpoint_every: Annotated[int, typer.Option(
        help="Checkpoint every N steps (and at the end).")] = FINETUNE["checkpoint_every"],
    log_every: Annotated[int, typer.Option(help="Log a metrics row every N steps.")] = FINETUNE["log_every"],
    device: Annotated[str, typer.Option(help="auto (GPU if any), cpu or cuda.")] = FINETUNE["device"],
    precision: PrecisionOpt = FINETUNE["precision"],
    compile: CompileOpt = FINETUNE["compile"],
    resume: Annotated[Path | None, typer.Option(help="Continue a fine-tuning run (its folder).")] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm progress bar.")] = True,
    tensorboard: TensorBoardOpt = None,
) -> None:
    """Fine-tune a backbone with its own supervised loss on downstream samples (or train it from scratch)."""
    from smartpretrain.train.tasks.export import read_encoder
    from smartpretrain.train.tasks.finetune import FinetuneConfig
    from smartpretrain.train.tasks.finetune import finetune as run_finetune

    to_tensorboard = check_tensorboard(tensorboard)
    if resume is not None:
        with clear_errors():
            config = FinetuneConfig.from_run(resume)
    else:
        if not shards:
            raise typer.BadParameter("give at least one --shards", param_hint="--shards")
        options = parse_model_options(model_option)
        if init is not None:
            with clear_errors():
                encoder = read_encoder(init)
            model = str(encoder["model"])
            options = {**encoder.get("model_options", {}), **options}
        config = FinetuneConfig(
            shards=list(shards), out=str(out), model=model, init=str(init) if init else None,
            history_steps=history_steps, future_steps=future_steps, epochs=epochs, max_steps=max_steps,
            batch_size=batch_size, lr=lr, weight_decay=weight_decay, warmup_steps=warmup_steps,
            warmup_epochs=warmup_epochs, warmup_start_lr=warmup_start_lr, final_lr=final_lr,
            final_weight_decay=final_weight_decay, seed=seed,
            workers=workers, skip_corrupt=skip_corrupt, checkpoint_every=checkpoint_every, log_every=log_every,
            device=device, precision=check_precision(precision), compile=compile, model_options=options)
    with clear_errors():
        if resume is None:
            _refuse_used_out(config.out)
        summary = run_finetune(config, resume=resume, progress=progress, tensorboard=to_tensorboard)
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
    scored: ScoredSet = DEFAULT_SCORED_SET,
    tensorboard: Annotated[bool | None, typer.Option(
        "--tensorboard/--no-tensorboard", show_default=False,
        help="Also write each run's results as TensorBoard scalars in RUN/tensorboard/eval/, at its last step; "
        "default: on when the tensorboard package is installed.")] = None,
) -> None:
    """minADE, minFDE, MR (2 m) and brier-minFDE for K = 6 and K = 1 on each --shards set (best mode by endpoint).

    Scores exactly each leaderboard's agents (AV1 AGENT, AV2 focal track, WOMD tracks_to_predict) unless
    --scored multi-agent. Several runs give one comparison table (e.g. pre-trained vs from scratch).
    """
    from smartpretrain.train.tasks.evaluate import evaluate, format_table

    if not shards:
        raise typer.BadParameter("give at least one --shards", param_hint="--shards")
    check_scored_set(scored)
    to_tensorboard = check_tensorboard(tensorboard)
    with clear_errors():
        results = {str(run): evaluate(run, list(shards), batch_size=batch_size, device=device, progress=progress,
                                      scored=scored) for run in runs}
        if to_tensorboard:
            from smartpretrain.train.runtime.metrics_sink import log_evaluation

            for run in runs:
                log_evaluation(run, results[str(run)])
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2) + "\n")
    typer.echo(format_table(results))


@app.command()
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
        help="Held-out scenarios read (the first ones of --shards, in stream order).")] = PRETRAIN["probe_scenarios"],
    batch_size: Annotated[int, typer.Option(
        help="Scenarios per retrieval batch: its windows t' are the candidates, so it sets chance.")]
        = PRETRAIN["probe_batch_size"],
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

    if not shards:
        raise typer.BadParameter("give at least one --shards (held-out shards)", param_hint="--shards")
    if scenarios < 2:
        raise typer.BadParameter("the probes need at least 2 scenarios", param_hint="--scenarios")
    if run is None and model is None:
        raise typer.BadParameter("give RUN (a run, checkpoint or encoder file) or --model for a random baseline",
                                 param_hint="RUN")
    with clear_errors():
        try:
            backbone, what = probe_backbone(run, model=model, model_options=parse_model_options(model_option),
                                            branch=branch, seed=seed)
        except ValueError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
        heldout = HeldOutSet.load(list(shards), backbone.history_steps, limit=scenarios)
        values = run_probes(backbone.to(device), heldout, device, batch_size)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"what": what, **values}, indent=2) + "\n")
    typer.echo(format_probes(values, what, heldout, batch_size))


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
    scored: ScoredSet = DEFAULT_SCORED_SET,
) -> None:
    """Predict the scored agents of every scenario: K modes with probabilities, to parquet (+ PNGs)."""
    from smartpretrain.train.tasks.evaluate import predict as run_predict

    if not shards:
        raise typer.BadParameter("give at least one --shards", param_hint="--shards")
    check_scored_set(scored)
    with clear_errors():
        counts = run_predict(run, list(shards), out, batch_size=batch_size, device=device, png_dir=png_dir,
                             scenario_ids=list(scenario or ()), png_limit=png_limit, scored=scored)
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
    from smartpretrain.train.plots.reconstruction import draw, find_scenario, reconstruction_pair
    from smartpretrain.train.tasks.pretrain import PretrainConfig

    sources = list(shards) if shards else PretrainConfig.from_run(run).shards
    try:
        pair, recon, truth = reconstruction_pair(run, find_scenario(
            sources, scenario, history=None if scenario else PretrainConfig.from_run(run).backbone().history_steps))
    except ValueError as exc:  # a run without a reconstruction (MAE, --no-trl) or a scenario without a pair
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    error = float(np.linalg.norm(recon - truth, axis=-1).mean())
    typer.echo(f"wrote {draw(pair, recon, out)} ({len(recon)} agents, mean reconstruction error {error:.2f} m)")


def _import_formats() -> list[str]:
    from smartpretrain.train.tasks.import_checkpoint import formats

    return formats()


@app.command("import-checkpoint")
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
    fresh = f"; {len(report.fresh)} decoder tensors not in it, left at their initialisation (fine-tune before " \
            f"evaluating)" if report.fresh else ""
    typer.echo(f"wrote {report.run}: {report.model} with {report.loaded} tensors of {checkpoint}{fresh}")


finish(app)  # plain usage lines, flags without a type, --version

if __name__ == "__main__":
    app()
