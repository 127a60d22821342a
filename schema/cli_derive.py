"""`sp-shards merge`, `filter`, `split`, `check-leakage`: new sets derived from others, and the check between them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer
from smartpretrain.schema.cli_common import INPUT_ERRORS, app, fail, output_dir
from smartpretrain.schema.codec import CODECS


@app.command()
def merge(
    parts: list[Path] = typer.Argument(..., help="Output folders of `sp-convert --part i/n` runs (searched for "
                                                 "manifest.part-*-of-*.json), or part manifests."),
    out: Path = typer.Option(..., "--out", "-o", help="The merged manifest.json to write (or its folder); shards "
                                                      "from other folders are hard-linked or copied beside it."),
) -> None:
    """Join the part manifests of one split into one complete, checked manifest. Refuses parts made with another
    schema or converter config (naming both), and any shard missing or not matching its sha256."""
    from smartpretrain.schema.merge import MergeError
    from smartpretrain.schema.merge import merge as merge_parts

    output_dir(out.parent if out.suffix == ".json" else out, "--out", out)
    try:
        manifest_path, manifest = merge_parts(list(parts), out)
    except MergeError as exc:
        raise fail(str(exc)) from exc
    except OSError as exc:
        raise fail(exc) from exc
    counts = manifest["counts"]
    typer.echo(f"{manifest['dataset']}/{manifest['split']}: {len(manifest['shards'])} shards, {counts['written']} "
               f"scenarios ({counts['skipped']} skipped) -> {manifest_path}")


def _ids(ids: list[str] | None, ids_file: Path | None) -> frozenset[str]:
    from smartpretrain.schema.select import read_ids

    return frozenset(ids or ()) | (read_ids(ids_file) if ids_file else frozenset())


def _report_written(written: list[tuple[Path, dict]]) -> None:
    for path, manifest in written:
        typer.echo(f"{manifest['dataset']}/{manifest['split']}: {manifest['counts']['written']} scenarios in "
                   f"{len(manifest['shards'])} shard(s) -> {path}")
    if not written:
        typer.echo("nothing matched: no set written", err=True)


@app.command("filter")
def filter_cmd(
    paths: list[str] = typer.Argument(..., help="Source manifests, shard-set folders or folders above them, or "
                                                "URLs."),
    out: Path = typer.Option(..., "--out", "-o", help="Output root: sets go to OUT/<dataset>/<split>/."),
    scenario_id: list[str] = typer.Option(None, "--id", help="Keep this scenario id (repeatable)."),
    ids_file: Path = typer.Option(None, "--ids-file", help="Keep the ids in this file (one per line)."),
    exclude_file: Path = typer.Option(None, "--exclude-file", help="Drop the ids in this file."),
    city: list[str] = typer.Option(None, "--city", help="Keep scenarios of this city (repeatable)."),
    min_agents: int = typer.Option(None, help="Keep scenarios with at least this many stored agents."),
    max_agents: int = typer.Option(None, help="Keep scenarios with at most this many stored agents."),
    split_name: str = typer.Option(None, "--split", help="Name of the output split (default: the source's)."),
    shard_size: int = typer.Option(None, help="Scenarios per output shard (default: the source's)."),
    codec: str = typer.Option(None, help=f"Re-encode the samples with this codec ({', '.join(CODECS)}; default: "
                                         "keep the source's bytes), e.g. blosc2-lz4 for a training cache."),
) -> None:
    """Write a new shard set (same format, valid for `validate`) with the scenarios that match every criterion
    (no criterion: all of them, e.g. to re-encode a set with --codec)."""
    from smartpretrain.schema.select import Criteria, SelectError, filter_sets, read_ids

    output_dir(out, "--out")
    try:
        criteria = Criteria(ids=_ids(scenario_id, ids_file), cities=frozenset(city or ()), min_agents=min_agents,
                            max_agents=max_agents,
                            exclude_ids=read_ids(exclude_file) if exclude_file else frozenset())
        _report_written(filter_sets(list(paths), out, criteria, shard_size=shard_size, split_name=split_name,
                                    codec=codec))
    except (SelectError, *INPUT_ERRORS) as exc:
        raise fail(exc) from exc


@app.command("split")
def split_cmd(
    paths: list[str] = typer.Argument(..., help="Source manifests, shard-set folders or folders above them, or "
                                                "URLs."),
    out: Path = typer.Option(..., "--out", "-o", help="Output root: sets go to OUT/<dataset>/<name>/."),
    into: list[str] = typer.Option(None, "--into", help="NAME=IDS_FILE: the ids in the file become split NAME "
                                                        "(repeatable; an id in two lists is refused)."),
    rest: str = typer.Option(None, help="Split name for the scenarios in no list (default: drop them)."),
    by_city: bool = typer.Option(False, "--by-city", help="One split '<split>-<city>' per city instead."),
    shard_size: int = typer.Option(None, help="Scenarios per output shard (default: the source's)."),
    codec: str = typer.Option(None, help="Re-encode the samples with this codec (default: keep the source's)."),
) -> None:
    """Partition shard sets into new named splits, by id lists or by city; samples get the new split name."""
    from smartpretrain.schema.select import SelectError, read_ids, split_sets

    output_dir(out, "--out")
    try:
        lists = {}
        for spec in into or []:
            name, sep, file = spec.partition("=")
            if not sep or not name or not file:
                raise SelectError(f"--into must look like NAME=IDS_FILE, got {spec!r}")
            lists[name] = read_ids(Path(file))
        _report_written(split_sets(list(paths), out, lists, rest=rest, by_city=by_city, shard_size=shard_size,
                                   codec=codec))
    except (SelectError, *INPUT_ERRORS) as exc:
        raise fail(exc) from exc


@app.command("check-leakage")
def check_leakage(
    paths: list[str] = typer.Argument(..., help="Shard sets (manifests, folders or URLs) to compare, e.g. train "
                                                "and val roots, or one folder above all splits."),
    json_out: Path = typer.Option(None, "--json", help="Write the JSON report here ('-': stdout)."),
    content: bool = typer.Option(False, "--content", help="Also flag identical agent tracks under other ids."),
) -> None:
    """Report scenario ids present in more than one split or set (exit code 1 when any is found)."""
    from smartpretrain.schema import leakage

    try:
        rep = leakage.check(list(paths), content=content)
    except INPUT_ERRORS as exc:
        raise fail(str(exc), 2) from exc
    text = json.dumps(rep, indent=2)
    if json_out is not None and str(json_out) == "-":
        sys.stdout.write(text + "\n")
    else:
        if json_out is not None:
            json_out.write_text(text + "\n")
        typer.echo(leakage.summary(rep))
    if rep["leakage"]:
        raise typer.Exit(1)
