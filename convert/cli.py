"""`sp-convert`: native datasets -> schema v1 shards, and generated samples in the native formats."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from smartpretrain.convert.config import DEFAULT_HORIZON, ConvertConfig, map_spacing_warning
from smartpretrain.convert.datasets import DATASETS, SAMPLE_SPLITS, get_format, get_sample_writer
from smartpretrain.convert.errors import OutputConflict
from smartpretrain.convert.job_array import PartError, part_from_environment
from smartpretrain.convert.summary import format_summary
from smartpretrain.convert.writer import convert_split
from smartpretrain.schema import DEFAULT_CODEC
from smartpretrain.schema.cli_help import finish
from smartpretrain.schema.codec import CODECS
from smartpretrain.schema.setio import OutputError, describe_os_error, ensure_output_dir

app = typer.Typer(
    help="Convert motion-forecasting datasets from their native layout into SmartPretrain shards "
         "(webdataset tars + manifest.json + skipped.jsonl, schema v1; see schema/SCHEMA.md).",
    no_args_is_help=True,
    add_completion=False,
)


def parse_part(text: str) -> tuple[int, int]:
    """'i/n' with 0 <= i < n: this job converts shards whose index % n == i. 'auto' (or 'auto/n'): i and n from
    the job array that started this process (Slurm array, Kubernetes Indexed Job; job_array.py)."""
    if text == "auto" or text.startswith("auto/"):
        count = None
        if text != "auto":
            try:
                count = int(text.removeprefix("auto/"))
            except ValueError as exc:
                raise typer.BadParameter(f"--part auto/n needs a number of parts, got {text!r}") from exc
        try:
            return part_from_environment(count=count)
        except PartError as exc:
            raise typer.BadParameter(str(exc), param_hint="--part") from exc
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError as exc:
        raise typer.BadParameter(f"--part must look like i/n (e.g. 0/4) or auto, got {text!r}") from exc
    if not 0 <= index < count:
        raise typer.BadParameter(f"--part {text}: need 0 <= i < n (parts are numbered from 0)")
    return index, count


def _convert(dataset: str, src: Path, out: Path, split: str | None, config: ConvertConfig, workers: int,
             part: str, quiet: bool) -> None:
    fmt = get_format(dataset)
    part_tuple = parse_part(part)  # before any work: a job array without its variables fails at once
    try:
        splits = fmt.discover(src, split)
    except (FileNotFoundError, ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    warning = map_spacing_warning(config.map_spacing_m)
    if warning:
        typer.echo(f"warning: {warning}", err=True)
    for split_name, items in splits.items():
        out_dir = out / dataset / split_name
        try:
            ensure_output_dir(out_dir)
            result = convert_split(items, out_dir, split_name, config, workers=workers, part=part_tuple,
                                   progress=not quiet)
        except OutputConflict as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
        except OutputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from exc
        except OSError as exc:  # met while writing (disk full, permissions changed, ...): say where, no traceback
            typer.echo(f"error: writing {out_dir}: {describe_os_error(exc, writing=True)}", err=True)
            raise typer.Exit(1) from exc
        typer.echo(format_summary(result))


# The options every converter shares, declared once (typer reads them from the Annotated types).
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output root; shards go to OUT/<dataset>/<split>/.")]
SplitOpt = Annotated[str | None, typer.Option(help="Split name when SRC is one split folder (default: its name).")]
SpacingOpt = Annotated[float, typer.Option(help="Resample every map polyline to this spacing, metres (shape kept "
                                                "within 5 cm; at least 0.1, a warning below 0.5).")]
HorizonOpt = Annotated[int, typer.Option(help="Pad every trajectory to this many steps (one T for every dataset, "
                                              "so shard sets mix).")]
TracksOpt = Annotated[str, typer.Option(help="'complete': keep only tracks valid on every native step (plus the "
                                             "focal/ego/scored ones), for pre-training; 'all': keep every track.")]
ShardSizeOpt = Annotated[int, typer.Option(help="Scenarios per shard.")]
WorkersOpt = Annotated[int, typer.Option(min=1, help="Processes (>= 1; 1 converts in this process); each converts "
                                                   "whole shards.")]
PartOpt = Annotated[str, typer.Option(help="i/n (0 <= i < n): convert only shards whose index % n == i, for job "
                                           "arrays; auto: i and n from a Slurm array (SLURM_ARRAY_TASK_*) or a "
                                           "Kubernetes Indexed Job (JOB_COMPLETION_INDEX + SP_PART_COUNT, or "
                                           "auto/n).")]
CodecOpt = Annotated[str, typer.Option(help=f"Array compression: {', '.join(CODECS)}.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]


def _run_converter(dataset: str, src: Path, out: Path, split: str | None, map_spacing: float, horizon: int,
                   tracks: str, shard_size: int, workers: int, part: str, codec: str, quiet: bool,
                   **dataset_options: object) -> None:
    if codec not in CODECS:
        raise typer.BadParameter(f"--codec must be one of {', '.join(CODECS)}")
    try:
        config = ConvertConfig(dataset, map_spacing_m=map_spacing, horizon=horizon, track_filter=tracks,
                               shard_size=shard_size, codec=codec, **dataset_options)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    _convert(dataset, src, out, split, config, workers, part, quiet)


@app.command("argoverse2")
def argoverse2(
    src: Annotated[Path, typer.Argument(help="An AV2 split folder of <id>/scenario_<id>.parquet + "
                                             "log_map_archive_<id>.json, or a folder of split folders.",
                                        exists=True, file_okay=False)],
    out: OutOpt = Path("shards"), split: SplitOpt = None, map_spacing: SpacingOpt = 1.0,
    horizon: HorizonOpt = DEFAULT_HORIZON, tracks: TracksOpt = "complete", shard_size: ShardSizeOpt = 256,
    workers: WorkersOpt = 1, part: PartOpt = "0/1", codec: CodecOpt = DEFAULT_CODEC, quiet: QuietOpt = False,
) -> None:
    """Convert Argoverse 2 motion-forecasting scenarios (110 steps at 10 Hz; 50 in the test split)."""
    _run_converter("argoverse2", src, out, split, map_spacing, horizon, tracks, shard_size, workers, part, codec,
                   quiet)


@app.command("argoverse1")
def argoverse1(
    src: Annotated[Path, typer.Argument(help="An AV1 split folder of <seq>.csv files (or its data/ folder), or a "
                                             "folder of split folders.", exists=True, file_okay=False)],
    map_dir: Annotated[Path, typer.Option("--map-dir", help="Folder with the city vector maps "
                                          "(pruned_argoverse_MIA_10316_vector_map.xml, "
                                          "pruned_argoverse_PIT_10314_vector_map.xml).",
                                          exists=True, file_okay=False)],
    map_radius: Annotated[float, typer.Option(help="Keep lanes within this many metres of any agent position.")
                          ] = 100.0,
    out: OutOpt = Path("shards"), split: SplitOpt = None, map_spacing: SpacingOpt = 1.0,
    horizon: HorizonOpt = DEFAULT_HORIZON, tracks: TracksOpt = "complete", shard_size: ShardSizeOpt = 256,
    workers: WorkersOpt = 1, part: PartOpt = "0/1", codec: CodecOpt = DEFAULT_CODEC, quiet: QuietOpt = False,
) -> None:
    """Convert Argoverse 1 forecasting sequences (50 steps at 10 Hz; 20 in test_obs) with cropped city maps."""
    from smartpretrain.convert.argoverse1.city_map import map_fingerprint

    _run_converter("argoverse1", src, out, split, map_spacing, horizon, tracks, shard_size, workers, part, codec,
                   quiet, map_radius_m=map_radius, map_dir=str(map_dir), map_fingerprint=map_fingerprint(map_dir))


@app.command("waymo")
def waymo(
    src: Annotated[Path, typer.Argument(help="A folder of TFRecord files of Scenario protos (or one file, or a "
                                             "glob), or a folder of split folders.")],
    out: OutOpt = Path("shards"), split: SplitOpt = None, map_spacing: SpacingOpt = 1.0,
    horizon: HorizonOpt = DEFAULT_HORIZON, tracks: TracksOpt = "complete", shard_size: ShardSizeOpt = 256,
    workers: WorkersOpt = 1, part: PartOpt = "0/1", codec: CodecOpt = DEFAULT_CODEC, quiet: QuietOpt = False,
) -> None:
    """Convert Waymo Open Motion scenarios (91 steps at 10 Hz; 11 in the test split)."""
    _run_converter("waymo", src, out, split, map_spacing, horizon, tracks, shard_size, workers, part, codec, quiet)


# `sp-convert sample`: one command for every format, dispatched through the dataset table.
DatasetName = Enum("DatasetName", [(name, name) for name in DATASETS], type=str)  # typer's choices come from an Enum
_DEFAULT_SPLITS = ", ".join(f"{name} {splits.default}" for name, splits in SAMPLE_SPLITS.items())
_TEST_SPLITS = ", ".join(f"{name} {splits.history_only}" for name, splits in SAMPLE_SPLITS.items())
SAMPLE_SPLIT_HELP = (f"Split to write (default: {_DEFAULT_SPLITS}); the test split ({_TEST_SPLITS}) holds the "
                     f"history only, as the dataset's own does.")


@app.command("sample", no_args_is_help=True)
def sample(
    dataset: Annotated[DatasetName, typer.Argument(help="The native format to write.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write the native files into.")],
    scenarios: Annotated[int, typer.Option(help="Number of scenarios.")] = 20,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed writes the same files.")] = 0,
    split: Annotated[str | None, typer.Option(help=SAMPLE_SPLIT_HELP, show_default=False)] = None,
    quiet: QuietOpt = False,
) -> None:
    """Simulate traffic scenes and write them in a native format (for demos and tests).

    argoverse2: <out>/<split>/<id>/ (parquet by av2's own serializer + map json).

    argoverse1: <out>/<split>/data/<seq>.csv, and the city maps in <out>/maps/.

    waymo: <out>/<split>/*.tfrecord of WOMD Scenario protos.
    """
    write = get_sample_writer(dataset.value)
    typer.echo(write(out, scenarios, seed, split or SAMPLE_SPLITS[dataset.value].default, not quiet))


finish(app)  # plain usage lines, flags without a type, --version

if __name__ == "__main__":
    app()
