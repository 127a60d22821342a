"""`sp-shards ls`, `dump`, `validate`, `stats`, `show`: read shard sets (paths or URLs) and say what is in them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer
from smartpretrain.schema.card import card_lines, license_name
from smartpretrain.schema.cli_common import INPUT_ERRORS, SETS_HELP, app, fail, needs_extra, output_dir
from smartpretrain.schema.codec import DecodeError, decode
from smartpretrain.schema.manifest import ManifestError
from smartpretrain.schema.mixing import mixing_problem, track_policy
from smartpretrain.schema.progress import progress_bar
from smartpretrain.schema.scenario import ARRAY_FIELDS, Scenario
from smartpretrain.schema.shardfile import ShardError, iter_shard
from smartpretrain.schema.shards import iter_scenarios
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.schema.show import DEFAULT_RADIUS_M
from smartpretrain.schema.validate import ValidationError, skip_list_failures, validate
from smartpretrain.schema.versioning import SchemaVersionError


@app.command("ls")
def ls(root: str = typer.Argument("shards", help=SETS_HELP),
       card: bool = typer.Option(False, "--card", help="Also print each set's dataset card: source and release, "
                                                       "licence and citation, converter options, track policy.")
       ) -> None:
    """One line per shard set: dataset/split, scenarios, skipped, shards, size, schema version, codec, track
    policy, licence; a warning when the sets differ in track policy or map spacing."""
    try:
        manifests = ShardSet.locate(root)
    except (ManifestError, OSError) as exc:
        raise fail(exc) from exc
    header = (f"{'set':<28} {'scenarios':>9} {'skipped':>7} {'shards':>6} {'MiB':>9}  schema  codec        "
              f"tracks    license          path")
    typer.echo(header)
    opened = []
    for location in manifests:
        try:
            shard_set = ShardSet.open(location)
        except (ManifestError, SchemaVersionError) as exc:
            if len(manifests) == 1 and isinstance(exc.__cause__, FileNotFoundError):
                raise fail(exc) from exc  # the one manifest named is not there (a URL is not looked up before)
            typer.echo(f"{'?':<28} {location}: {exc}")
            continue
        opened.append(shard_set)
        m = shard_set.manifest
        size = sum(s["bytes"] for s in m["shards"]) / 2**20
        name = f"{m['dataset']}/{m['split']}" + ("" if m.get("complete", True) else " (incomplete)")
        typer.echo(f"{name:<28} {m['counts']['written']:>9} {m['counts']['skipped']:>7} {len(m['shards']):>6} "
                   f"{size:>9.2f}  {m['schema_version']:<7} {m['codec']:<12} {track_policy(m) or '?':<9} "
                   f"{license_name(m):<16} {shard_set.root}")
        if card:
            for line in card_lines(m):
                typer.echo(f"    {line}")
    if (problem := mixing_problem(opened)) is not None:
        typer.echo(f"warning: {problem}", err=True)


def _jsonable(array: np.ndarray) -> list:
    if array.dtype.kind == "f":
        as_object = array.astype(object)
        as_object[np.isnan(array)] = None  # JSON has no NaN; SCHEMA.md: NaN means "not given"
        return as_object.tolist()
    return array.tolist()


def scenario_to_json(key: str, scenario: Scenario) -> dict:
    """A scenario as plain JSON: metadata, track ids and every array as nested lists, named as in SCHEMA.md."""
    out: dict = {"key": key, **scenario.meta(), "track_id": list(scenario.track_id)}
    for name in ARRAY_FIELDS:
        out[name] = _jsonable(getattr(scenario, name))
    return out


def _iter_any(path: str):
    """A bare local .tar shard (no manifest, no checksum) or anything iter_scenarios accepts."""
    if path.endswith(".tar") and Path(path).is_file():
        for key, blob in iter_shard(Path(path), Path(path).read_bytes()):
            yield key, decode(blob)
    else:
        for sample in iter_scenarios(path):
            yield sample.key, sample.scenario


@app.command()
def dump(
    path: str = typer.Argument(..., help="A shard (.tar), or " + SETS_HELP[0].lower() + SETS_HELP[1:]),
    scenario: list[str] = typer.Option(None, "--scenario", "-s", help="Only this scenario id (repeatable)."),
    limit: int = typer.Option(0, help="Stop after this many scenarios (0: all)."),
) -> None:
    """Print decoded scenarios as JSON lines (arrays as nested lists, NaN as null)."""
    wanted = set(scenario or [])
    printed = 0
    try:
        for key, sc in _iter_any(path):
            if wanted and sc.scenario_id not in wanted:
                continue
            sys.stdout.write(json.dumps(scenario_to_json(key, sc)) + "\n")
            printed += 1
            if limit and printed >= limit:
                break
    except INPUT_ERRORS as exc:
        raise fail(exc) from exc
    if wanted and printed < len(wanted):
        raise fail(f"scenario(s) not found under {path}: {', '.join(sorted(wanted))}")


@app.command("validate")
def validate_cmd(
    path: str = typer.Argument("shards", help=SETS_HELP),
) -> None:
    """Check every shard's size and sha256 against its manifest (and its record's sha256 and member sha256s),
    decode and validate() every sample. (Over HTTP a folder cannot be listed: stray .tar files go unseen.)"""
    try:
        manifests = ShardSet.locate(path)
    except (ManifestError, OSError) as exc:
        raise fail(exc) from exc
    failures: list[str] = []
    checked = 0
    for location in manifests:
        try:
            shard_set = ShardSet.open(location)
        except (ManifestError, SchemaVersionError) as exc:
            failures.append(str(exc))
            continue
        manifest = shard_set.manifest
        failures.extend(skip_list_failures(shard_set))
        for extra in shard_set.unlisted_shards() or ():
            failures.append(f"{extra}: shard not listed in {Path(location).name}")
        for shard, entry in enumerate(progress_bar(manifest["shards"], unit="shard",
                                                   desc=f"{manifest['dataset']}/{manifest['split']}")):
            where = shard_set.location(shard)
            try:
                count = 0
                data = bytes(shard_set.read_shard(shard))
                failures.extend(shard_set.record_failures(shard, data))
                for key, blob in iter_shard(where, data):
                    count += 1
                    try:
                        sc = decode(blob)
                        validate(sc)
                        if (sc.dataset, sc.split) != (manifest["dataset"], manifest["split"]):
                            raise ValueError(f"sample says {sc.dataset}/{sc.split}, manifest "
                                             f"{manifest['dataset']}/{manifest['split']}")
                    except (DecodeError, ValidationError, SchemaVersionError, ValueError) as exc:
                        failures.append(f"{where}: {key}: {exc}")
                if count != entry["count"]:
                    failures.append(f"{where}: {count} samples, manifest says {entry['count']}")
                checked += count
            except ShardError as exc:
                failures.append(str(exc))
    for failure in failures:
        typer.echo(f"FAIL {failure}", err=True)
    typer.echo(f"{checked} scenarios in {len(manifests)} shard set(s) checked, {len(failures)} failure(s)")
    if failures:
        raise typer.Exit(1)


@app.command()
def stats(
    paths: list[str] = typer.Argument(..., help="Manifests, shard-set folders or folders above them, or URLs."),
    json_out: Path = typer.Option(None, "--json", help="Write the JSON report here ('-': stdout, instead of "
                                                       "the Markdown)."),
    markdown_out: Path = typer.Option(None, "--markdown", "--md", help="Write the Markdown report here "
                                                                      "(default: stdout)."),
    png_dir: Path = typer.Option(None, "--png-dir", help="Write one PNG of histograms per dataset here."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Per-dataset report: scenarios, agents by type/category, complete vs incomplete tracks before filtering,
    valid-length histogram, polylines by type, points per polyline, skip reasons. Checks every sha256."""
    from smartpretrain.schema import stats as stats_mod

    for option, target, folder in (
            ("--json", json_out, None if json_out is None or str(json_out) == "-" else json_out.parent),
            ("--md", markdown_out, None if markdown_out is None else markdown_out.parent),
            ("--png-dir", png_dir, png_dir)):
        if folder is not None:
            output_dir(folder, option, target)
    try:
        rep = stats_mod.report(stats_mod.collect(list(paths), progress=not quiet))
    except INPUT_ERRORS as exc:
        raise fail(exc) from exc
    text = json.dumps(rep, indent=2)
    md = stats_mod.markdown(rep)
    try:
        if json_out is not None and str(json_out) != "-":
            json_out.write_text(text + "\n")
        if markdown_out is not None:
            markdown_out.write_text(md)
        pngs = stats_mod.write_pngs(rep, png_dir) if png_dir is not None else []
    except OSError as exc:
        raise fail(exc) from exc
    except ImportError as exc:
        raise needs_extra(exc, "plots", "sp-shards stats --png-dir") from exc
    if json_out is not None and str(json_out) == "-":
        sys.stdout.write(text + "\n")
    elif markdown_out is None:
        sys.stdout.write(md)
    for png in pngs:
        typer.echo(f"wrote {png}", err=True)
    for dataset in rep["datasets"].values():
        for warning in dataset["total"]["warnings"]:
            typer.echo(f"warning: {warning}", err=True)


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise typer.BadParameter(f"--size must look like 1000x800, got {text!r}") from exc
    if not (64 <= width <= 8000 and 64 <= height <= 8000):
        raise typer.BadParameter("--size: each side between 64 and 8000 pixels")
    return width, height


@app.command()
def show(
    path: str = typer.Argument(..., help=SETS_HELP),
    scenario: str = typer.Option(None, "--scenario", "-s", help="The scenario id to draw (its true id, as in dump)."),
    out: Path = typer.Option(..., "--out", "-o", help="PNG file (one scenario) or folder (with --all)."),
    all_: bool = typer.Option(False, "--all", help="Draw a gallery: one PNG per scenario into the --out folder."),
    limit: int = typer.Option(12, help="With --all: at most this many scenarios (0: all)."),
    size: str = typer.Option("1000x1000", help="Image size in pixels, WIDTHxHEIGHT."),
    radius: float = typer.Option(DEFAULT_RADIUS_M, "--radius", min=0.0, metavar="M",
                                 help="Show this many metres around the focal agent (else the ego) at the current "
                                      "step; 0: frame every agent."),
) -> None:
    """Draw a scenario: map polylines by type (single-point features as markers), agent histories (solid) and
    futures (dashed) coloured by type, focal (star) and ego (square) at the current step; --radius metres around
    the focal agent."""
    from smartpretrain.schema import show as show_mod

    pixels = _size(size)
    if all_ == (scenario is not None):
        raise fail("give either --scenario ID or --all", 2)
    output_dir(out if all_ else out.parent, "--out", out)
    try:
        if all_:
            written = list(show_mod.gallery(path, out, limit, pixels, radius))
            typer.echo(f"wrote {len(written)} picture(s) to {out}")
        else:
            png = show_mod.render(show_mod.find_scenario(path, scenario), out, pixels, radius=radius)
            typer.echo(f"wrote {png}")
    except show_mod.ScenarioNotFound as exc:
        raise fail(str(exc)) from exc
    except ImportError as exc:
        raise needs_extra(exc, "plots", "sp-shards show") from exc
    except INPUT_ERRORS as exc:
        raise fail(exc) from exc
