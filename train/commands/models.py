"""`sp-train models`: the registered backbone families, their presets and recipes, and the objectives."""

from __future__ import annotations

import json
from typing import Annotated

import typer


def models(
    presets_only: Annotated[bool, typer.Option(
        "--names", help="Only the preset names, one a line (bench/gpu_check.sh loops over them).")] = False,
) -> None:
    """The registered backbones: presets, parameter counts, and the pre-training and fine-tuning recipes that
    fill unset schedule options; and the pre-training objectives with the families each can train."""
    from smartpretrain.train.backbones.registry import FAMILIES, presets

    if presets_only:
        for name in presets():
            typer.echo(name)
        return
    for family in FAMILIES:
        show_family(family)
    show_objectives()


def show_family(family) -> None:
    from smartpretrain.train.backbones.registry import build

    typer.echo(family.name)
    for name in sorted(family.presets):
        count = sum(p.numel() for p in build(name).parameters())
        typer.echo(f"  {name}: {count:,} parameters")
    for kind in ("pretrain", "finetune"):
        r = family.recipe(kind)
        warmup = "5% of the run" if r.warmup_epochs is None else f"{r.warmup_epochs:g} epochs"
        decay = f"{r.weight_decay:g}" + ("" if r.final_weight_decay is None else f" -> {r.final_weight_decay:g}")
        clip = "" if r.grad_clip_norm is None else f", gradient norm clipped to {r.grad_clip_norm:g}"
        typer.echo(f"  {kind}: {r.epochs} epochs, lr {r.lr:g} (warm-up {warmup} from {r.warmup_start_lr:g}, "
                   f"cosine to {r.final_lr:g}), weight decay {decay}{clip}" + (f"  [{r.source}]" if r.source else ""))
    if family.pretrain_options:
        typer.echo(f"  pre-trained with {json.dumps(dict(family.pretrain_options))} (fine-tuning: the preset's)")


def show_objectives() -> None:
    from smartpretrain.train.backbones.registry import FAMILIES
    from smartpretrain.train.runtime.objectives import OBJECTIVES

    typer.echo("objectives (sp-train pretrain --objective NAME)")
    for objective in OBJECTIVES:
        accepted = objective.accepted_type()
        trains = [f.name for f in FAMILIES if isinstance(f.factory, type) and issubclass(f.factory, accepted)]
        typer.echo(f"  {objective.name}: {objective.help}; trains {', '.join(trains) or 'no registered family'}")
