"""`sp-convert`: native datasets -> schema v1 shards, and generated samples in the native formats."""

from __future__ import annotations

from pathlib import Path

import typer

from ..schema import DEFAULT_CODEC
from ..schema.codec import CODECS
from .config import ConvertConfig
from .datasets import get_format
from .errors import OutputConflict
from .summary import format_summary
from .writer import convert_split

app = typer.Typer(
    help="Convert motion-forecasting datasets from their native layout into SmartPretrain shards "
         "(webdataset tars + manifest.json + skipped.jsonl, schema v1; see schema/SCHEMA.md).",
    no_args_is_help=True,
    add_completion=False,
)
sample_app = typer.Typer(help="Generate small synthetic datasets written in a native format (for demos and tests).",
                         no_args_is_help=True)
app.add_typer(sample_app, name="sample")


def parse_part(text: str) -> tuple[int, int]:
    """'i/n' with 0 <= i < n: this job converts shards whose index % n == i."""
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError as exc:
        raise typer.BadParameter(f"--part must look like i/n (e.g. 0/4), got {text!r}") from exc
    if not 0 <= index < count:
        raise typer.BadParameter(f"--part {text}: need 0 <= i < n (parts are numbered from 0)")
    return index, count


def _convert(dataset: str, src: Path, out: Path, split: str | None, config: ConvertConfig, workers: int,
             part: str, quiet: bool) -> None:
    fmt = get_format(dataset)
    try:
        splits = fmt.discover(src, split)
    except (FileNotFoundError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    part_tuple = parse_part(part)
    for split_name, items in splits.items():
        try:
            result = convert_split(items, out / dataset / split_name, split_name, config, workers=workers,
                                   part=part_tuple, progress=not quiet)
        except OutputConflict as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
        typer.echo(format_summary(result))


@app.command("argoverse2")
def argoverse2(
    src: Path = typer.Argument(..., help="An AV2 split folder of <id>/scenario_<id>.parquet + "
                                         "log_map_archive_<id>.json, or a folder of split folders.",
                               exists=True, file_okay=False),
    out: Path = typer.Option(Path("shards"), "--out", "-o", help="Output root; shards go to OUT/argoverse2/<split>/."),
    split: str = typer.Option(None, help="Split name when SRC is one split folder (default: the folder's name)."),
    map_spacing: float = typer.Option(1.0, help="Resample every map polyline to this spacing, metres."),
    horizon: int = typer.Option(110, help="Pad every trajectory to this many steps (>= the native 110)."),
    tracks: str = typer.Option("complete", help="'complete': keep only tracks valid on every native step "
                                                "(plus focal and AV), for pre-training; 'all': keep every track."),
    shard_size: int = typer.Option(256, help="Scenarios per shard."),
    workers: int = typer.Option(1, help="Processes; each converts whole shards."),
    part: str = typer.Option("0/1", help="i/n: convert only shards with index % n == i (for job arrays)."),
    codec: str = typer.Option(DEFAULT_CODEC, help=f"Array compression: {', '.join(CODECS)}."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Convert Argoverse 2 motion-forecasting scenarios."""
    try:
        config = ConvertConfig("argoverse2", map_spacing_m=map_spacing, horizon=horizon, track_filter=tracks,
                               shard_size=shard_size, codec=codec)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if codec not in CODECS:
        raise typer.BadParameter(f"--codec must be one of {', '.join(CODECS)}")
    _convert("argoverse2", src, out, split, config, workers, part, quiet)


@sample_app.command("argoverse2")
def sample_argoverse2(
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write <split>/<id>/ scenario folders into."),
    scenarios: int = typer.Option(20, help="Number of scenarios."),
    seed: int = typer.Option(0, help="Random seed; the same seed writes the same files."),
    split: str = typer.Option("train", help="Split to write ('test' writes history only, as AV2 does)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Simulate traffic scenes and write them as native Argoverse 2 files (av2's own parquet serializer)."""
    from .argoverse2.write import write_sample

    paths = write_sample(out / split, scenarios, seed, split=split, progress=not quiet)
    typer.echo(f"wrote {len(paths)} Argoverse 2 scenarios to {out / split}")


if __name__ == "__main__":
    app()
