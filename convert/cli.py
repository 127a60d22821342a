"""`sp-convert`: native datasets -> schema v1 shards, and generated samples in the native formats.

The commands come from the dataset registry (convert/datasets.py): one `sp-convert <dataset> SRC` per plug-in, its
own options declared by the plug-in and the shared ones written once here; `sp-convert sample <dataset>` for those
with a sample writer. A plug-in installed beside this package appears with no edit here.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
from smartpretrain.convert.config import DEFAULT_HORIZON, ConvertConfig, map_spacing_warning
from smartpretrain.convert.datasets import DATASETS, PluginError, get_dataset, sample_datasets
from smartpretrain.convert.errors import HORIZON_REASON, OutputConflict, native_steps_of
from smartpretrain.convert.item_names import escaped, is_utf8
from smartpretrain.convert.job_array import PartError, part_from_environment
from smartpretrain.convert.plugin import DatasetOption, DatasetPlugin
from smartpretrain.convert.summary import format_summary
from smartpretrain.convert.writer import ConversionResult, convert_split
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


def _convert(plugin: DatasetPlugin, src: Path, out: Path, split: str | None, config: ConvertConfig, workers: int,
             part: str, quiet: bool) -> None:
    part_tuple = parse_part(part)  # before any work: a job array without its variables fails at once
    if not is_utf8(str(src)):
        typer.echo(f"error: SRC {escaped(str(src))} is not a UTF-8 name (manifests and skip lists are UTF-8 JSON): "
                   f"rename it", err=True)
        raise typer.Exit(2)
    try:
        splits = plugin.find_items(src, split, config)
    except (FileNotFoundError, ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    warning = map_spacing_warning(config.map_spacing_m)
    if warning:
        typer.echo(f"warning: {warning}", err=True)
    failed = False
    for split_name, items in splits.items():
        out_dir = out / plugin.name / split_name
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
        problem = horizon_problem(result, config.horizon)
        if problem is not None:
            fatal, text = problem
            typer.echo(f"{'error' if fatal else 'warning'}: {text}", err=True)
            failed |= fatal
    if failed:
        raise typer.Exit(1)


def horizon_problem(result: ConversionResult, horizon: int) -> tuple[bool, str] | None:
    """(whether nothing was written, the message) when `--horizon` is shorter than some scenarios of the split:
    those are skipped, and a run that skipped every scenario so must not end as if it had converted them."""
    lengths = [n for s in result.skipped if s["reason"] == HORIZON_REASON
               if (n := native_steps_of(s["detail"])) is not None]
    if not lengths:
        return None
    counts, manifest = result.manifest["counts"], result.manifest
    where = f"{manifest['dataset']}/{manifest['split']}"
    return counts["written"] == 0, (
        f"--horizon {horizon} is shorter than {len(lengths)} of the {counts['found']} scenarios of {where} (their "
        f"native length: up to {max(lengths)} steps), which were skipped; use --horizon {max(lengths)} or more")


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
    _convert(config.plugin, src, out, split, config, workers, part, quiet)


# The shared options of every `sp-convert <dataset>` command, after the dataset's own: (parameter, type, default).
SHARED_OPTIONS: tuple[tuple[str, object, object], ...] = (
    ("out", OutOpt, Path("shards")), ("split", SplitOpt, None), ("map_spacing", SpacingOpt, 1.0),
    ("horizon", HorizonOpt, DEFAULT_HORIZON), ("tracks", TracksOpt, "complete"), ("shard_size", ShardSizeOpt, 256),
    ("workers", WorkersOpt, 1), ("part", PartOpt, "0/1"), ("codec", CodecOpt, DEFAULT_CODEC),
    ("quiet", QuietOpt, False))
_TAKEN_NAMES = {"src", *(name for name, _, _ in SHARED_OPTIONS)}
_TAKEN_FLAGS = {"--" + name.replace("_", "-") for name in _TAKEN_NAMES} | {"-o", "-q", "--help", "--version"}


def _src_type(plugin: DatasetPlugin) -> object:
    must_be_dir = {"exists": True, "file_okay": False} if plugin.src_kind == "dir" else {}
    return Annotated[Path, typer.Argument(help=plugin.src_help, **must_be_dir)]


def _option_type(option: DatasetOption) -> object:
    """The typer declaration of a plug-in's option: its flag, help and (for a Path) what must exist."""
    checks = {"exists": True, "file_okay": option.path_kind != "dir", "dir_okay": option.path_kind != "file"} \
        if option.path_kind else {}
    value_type = option.type if option.required or option.default is not None else option.type | None
    return Annotated[value_type, typer.Option(option.cli_flag, help=option.help, **checks)]


def converter_command(plugin: DatasetPlugin) -> Callable[..., None]:
    """`sp-convert <plugin.name> SRC ...`: SRC, the plug-in's own options (its declaration order), the shared ones."""
    own = [option for option in plugin.options if option.on_command_line]
    clash = [o.name for o in own if o.name in _TAKEN_NAMES or o.cli_flag in _TAKEN_FLAGS]
    if clash:
        raise PluginError(f"dataset plug-in {plugin.name} declares options sp-convert already has: {', '.join(clash)}")

    def command(**values: Any) -> None:
        shared = {name: values.pop(name) for name, _, _ in SHARED_OPTIONS}
        _run_converter(plugin.name, values.pop("src"), **shared, **values)

    keyword = inspect.Parameter.KEYWORD_ONLY
    params = [inspect.Parameter("src", keyword, annotation=_src_type(plugin))]
    params += [inspect.Parameter(o.name, keyword, annotation=_option_type(o),
                                 default=inspect.Parameter.empty if o.required else o.default) for o in own]
    params += [inspect.Parameter(name, keyword, annotation=kind, default=default)
               for name, kind, default in SHARED_OPTIONS]
    command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    command.__annotations__ = {p.name: p.annotation for p in params}
    command.__name__ = command.__qualname__ = plugin.name.replace("-", "_")
    command.__doc__ = plugin.summary
    return command


for _plugin in DATASETS.plugins():
    app.command(_plugin.name, help=_plugin.summary)(converter_command(_plugin))


# `sp-convert sample`: one command for every format that has a sample writer, dispatched through the registry.
_SAMPLED = sample_datasets()
DatasetName = Enum("DatasetName", [(p.name, p.name) for p in _SAMPLED], type=str)  # typer's choices: an Enum
_DEFAULT_SPLITS = ", ".join(f"{p.name} {p.sample_splits.default}" for p in _SAMPLED if p.sample_splits)
_TEST_SPLITS = ", ".join(f"{p.name} {p.sample_splits.history_only}" for p in _SAMPLED if p.sample_splits)
SAMPLE_SPLIT_HELP = (f"Split to write (default: {_DEFAULT_SPLITS}); the test split ({_TEST_SPLITS}) holds the "
                     f"history only, as the dataset's own does.")
SAMPLE_HELP = "\n\n".join(["Simulate traffic scenes and write them in a native format (for demos and tests)."]
                           + [f"{p.name}: {p.sample_layout}" for p in _SAMPLED if p.sample_layout])


@app.command("sample", no_args_is_help=True, help=SAMPLE_HELP)
def sample(
    dataset: Annotated[DatasetName, typer.Argument(help="The native format to write.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder to write the native files into.")],
    scenarios: Annotated[int, typer.Option(help="Number of scenarios.")] = 20,
    seed: Annotated[int, typer.Option(help="Random seed; the same seed writes the same files.")] = 0,
    split: Annotated[str | None, typer.Option(help=SAMPLE_SPLIT_HELP, show_default=False)] = None,
    quiet: QuietOpt = False,
) -> None:
    plugin = get_dataset(dataset.value)
    assert plugin.write_sample is not None and plugin.sample_splits is not None  # the choices hold only these
    typer.echo(plugin.write_sample(out, scenarios, seed, split or plugin.sample_splits.default, not quiet))


finish(app)  # plain usage lines, flags without a type, --version

if __name__ == "__main__":
    app()
