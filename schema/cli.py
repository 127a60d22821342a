"""`sp-shards`: list, dump, validate, describe, draw, merge, derive, leak-check and serve shard sets.

Each command's logic lives in its own module (stats, show, merge, select, leakage, serve; reading through
shardset.ShardSet, so every command that reads sets takes local paths and URLs alike); this file parses options,
prints, and maps errors to one clear line on stderr and an exit code.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer
from smartpretrain.schema.card import card_lines, license_name
from smartpretrain.schema.cli_help import finish
from smartpretrain.schema.codec import CODECS, DecodeError, decode
from smartpretrain.schema.extras import missing_extra
from smartpretrain.schema.manifest import ManifestError
from smartpretrain.schema.mixing import mixing_problem, track_policy
from smartpretrain.schema.progress import progress_bar
from smartpretrain.schema.scenario import ARRAY_FIELDS, Scenario
from smartpretrain.schema.setio import OutputError, describe_os_error, ensure_output_dir
from smartpretrain.schema.shardfile import ShardError, iter_shard
from smartpretrain.schema.shards import iter_scenarios
from smartpretrain.schema.shardset import ShardSet
from smartpretrain.schema.show import DEFAULT_RADIUS_M
from smartpretrain.schema.storage import RemoteError
from smartpretrain.schema.validate import ValidationError, skip_list_failures, validate
from smartpretrain.schema.versioning import SchemaVersionError

app = typer.Typer(help="Inspect and manage SmartPretrain shard sets (schema/SCHEMA.md): ls, dump, validate, stats, "
                       "show, merge, filter, split, check-leakage, index, mirror, serve (schema/SERVING.md).",
                  no_args_is_help=True, add_completion=False)
# What a damaged, mismatched or foreign input raises: every command turns these into `error: ...`, exit 1.
INPUT_ERRORS = (ManifestError, ShardError, DecodeError, SchemaVersionError, OSError)


def _fail(message: str | Exception, code: int = 1) -> typer.Exit:
    """`error: ...` on stderr (an OSError in words: path and reason) and the exit to raise."""
    if isinstance(message, OSError) and not isinstance(message, RemoteError):  # a RemoteError names its URL
        message = describe_os_error(message)
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def _missing_extra(exc: ImportError, extra: str, what: str) -> typer.Exit:
    """`error: ... needs the [extra] extra ...` for an optional package that is not installed; other import errors
    (bugs) are raised as they are."""
    problem = missing_extra(exc, extra, what)
    if problem is None:
        raise exc
    return _fail(problem)


def _output_dir(path: Path, option: str, shown: Path | None = None) -> None:
    """Refuse, in one line, an output folder (of the file `shown`) that cannot be written, before doing any work."""
    try:
        ensure_output_dir(path, option, shown)
    except OutputError as exc:
        raise _fail(str(exc)) from exc


# Where a command reads shard sets from: a path, or a URL (typer's Path would fold the `//` of a URL).
SETS_HELP = ("A shard-set folder, a manifest, or a folder above them; or an http(s)://, s3:// or gs:// URL of one, "
             "or of a root with index.json (URL#dataset/split selects sets).")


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
        raise _fail(exc) from exc
    header = (f"{'set':<28} {'scenarios':>9} {'skipped':>7} {'shards':>6} {'MiB':>9}  schema  codec        "
              f"tracks    license          path")
    typer.echo(header)
    opened = []
    for location in manifests:
        try:
            shard_set = ShardSet.open(location)
        except (ManifestError, SchemaVersionError) as exc:
            if len(manifests) == 1 and isinstance(exc.__cause__, FileNotFoundError):
                raise _fail(exc) from exc  # the one manifest named is not there (a URL is not looked up before)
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
        raise _fail(exc) from exc
    if wanted and printed < len(wanted):
        raise _fail(f"scenario(s) not found under {path}: {', '.join(sorted(wanted))}")


@app.command("validate")
def validate_cmd(
    path: str = typer.Argument("shards", help=SETS_HELP),
) -> None:
    """Check every shard's size and sha256 against its manifest (and its record's sha256 and member sha256s),
    decode and validate() every sample. (Over HTTP a folder cannot be listed: stray .tar files go unseen.)"""
    try:
        manifests = ShardSet.locate(path)
    except (ManifestError, OSError) as exc:
        raise _fail(exc) from exc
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
            _output_dir(folder, option, target)
    try:
        rep = stats_mod.report(stats_mod.collect(list(paths), progress=not quiet))
    except INPUT_ERRORS as exc:
        raise _fail(exc) from exc
    text = json.dumps(rep, indent=2)
    md = stats_mod.markdown(rep)
    try:
        if json_out is not None and str(json_out) != "-":
            json_out.write_text(text + "\n")
        if markdown_out is not None:
            markdown_out.write_text(md)
        pngs = stats_mod.write_pngs(rep, png_dir) if png_dir is not None else []
    except OSError as exc:
        raise _fail(exc) from exc
    except ImportError as exc:
        raise _missing_extra(exc, "plots", "sp-shards stats --png-dir") from exc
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
        raise _fail("give either --scenario ID or --all", 2)
    _output_dir(out if all_ else out.parent, "--out", out)
    try:
        if all_:
            written = list(show_mod.gallery(path, out, limit, pixels, radius))
            typer.echo(f"wrote {len(written)} picture(s) to {out}")
        else:
            png = show_mod.render(show_mod.find_scenario(path, scenario), out, pixels, radius=radius)
            typer.echo(f"wrote {png}")
    except show_mod.ScenarioNotFound as exc:
        raise _fail(str(exc)) from exc
    except ImportError as exc:
        raise _missing_extra(exc, "plots", "sp-shards show") from exc
    except INPUT_ERRORS as exc:
        raise _fail(exc) from exc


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

    _output_dir(out.parent if out.suffix == ".json" else out, "--out", out)
    try:
        manifest_path, manifest = merge_parts(list(parts), out)
    except MergeError as exc:
        raise _fail(str(exc)) from exc
    except OSError as exc:
        raise _fail(exc) from exc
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

    _output_dir(out, "--out")
    try:
        criteria = Criteria(ids=_ids(scenario_id, ids_file), cities=frozenset(city or ()), min_agents=min_agents,
                            max_agents=max_agents,
                            exclude_ids=read_ids(exclude_file) if exclude_file else frozenset())
        _report_written(filter_sets(list(paths), out, criteria, shard_size=shard_size, split_name=split_name,
                                    codec=codec))
    except (SelectError, *INPUT_ERRORS) as exc:
        raise _fail(exc) from exc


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

    _output_dir(out, "--out")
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
        raise _fail(exc) from exc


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
        raise _fail(str(exc), 2) from exc
    text = json.dumps(rep, indent=2)
    if json_out is not None and str(json_out) == "-":
        sys.stdout.write(text + "\n")
    else:
        if json_out is not None:
            json_out.write_text(text + "\n")
        typer.echo(leakage.summary(rep))
    if rep["leakage"]:
        raise typer.Exit(1)


@app.command("index")
def index_cmd(
    root: Path = typer.Argument(Path("shards"), metavar="DIR", help="Folder above the sets (e.g. what `serve` "
                                                                    "serves, or what is uploaded to a bucket)."),
) -> None:
    """Write DIR/index.json: every set under DIR (dataset, split, schema, codec, track policy, counts, manifest
    path), so a reader given the root URL of a static server or bucket can see what is there (schema/SERVING.md).
    Run it again after adding a set; upload it after the sets."""
    from smartpretrain.schema.catalog import write_index

    if not root.is_dir():
        raise _fail(f"{root}: not a folder")
    _output_dir(root, "DIR")
    try:
        path, index, problems = write_index(root)
    except OSError as exc:
        raise _fail(exc) from exc
    for problem in problems:
        typer.echo(f"warning: left out {problem}", err=True)
    typer.echo(f"{len(index['sets'])} set(s) -> {path}")


@app.command()
def mirror(
    source: str = typer.Argument(..., metavar="SRC", help="What to copy: " + SETS_HELP[0].lower() + SETS_HELP[1:] +
                                 " A root with index.json copies every set it lists (URL#dataset/split: some)."),
    dest: Path = typer.Argument(..., metavar="DIR", help="Local folder; sets keep the index's layout, else go to "
                                                         "DIR/<dataset>/<split>/."),
    select: str = typer.Option(None, "--select", help="Only the sets whose dataset/split matches this glob, "
                                                      "e.g. argoverse2/train, 'waymo/*'."),
    jobs: int = typer.Option(4, "--jobs", "-j", min=1, help="Shards downloaded at once."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Download shard sets with every check (manifest, each record against index_sha256, each shard's size and
    sha256, each member against member_sha256), resumably: files land under temp names and are renamed when
    checked, the manifest last; a rerun keeps the shards already verified and fetches the rest."""
    from smartpretrain.schema.mirror import mirror as mirror_sets

    _output_dir(dest, "DIR")
    failed = 0

    def report(result) -> None:
        nonlocal failed
        for failure in result.failures:
            typer.echo(f"FAIL {failure}", err=True)
        failed += len(result.failures)
        state = "complete" if result.complete else f"INCOMPLETE ({len(result.failures)} shard(s) failed; rerun)"
        typer.echo(f"{result.name}: {result.fetched} shard(s) fetched, {result.kept} kept -> {result.folder} "
                   f"[{state}]")

    try:
        mirror_sets(source, dest, select=select, jobs=jobs, progress=not quiet, on_set=report)
    except INPUT_ERRORS as exc:
        raise _fail(exc) from exc
    if failed:
        raise typer.Exit(1)


@app.command()
def serve(
    root: Path = typer.Argument(Path("shards"), help="Folder to serve (its files only, no listings)."),
    port: int = typer.Option(8000, help="TCP port (0: any free port)."),
    host: str = typer.Option("127.0.0.1", help="Address to bind (0.0.0.0 to share on the network)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No request log."),
) -> None:
    """Serve a shard tree over HTTP for a quick share: Range requests (206/416), no directory traversal, immutable
    caching for shards; GET / (and /index.json) lists the sets. For production see schema/SERVING.md (nginx,
    object stores)."""
    from smartpretrain.schema.serve import make_server, serve_until_interrupted

    try:
        server = make_server(root, host, port, quiet)
    except OSError as exc:
        raise _fail(str(exc)) from exc
    bound_host, bound_port = server.server_address[:2]
    typer.echo(f"serving {root} at http://{bound_host}:{bound_port}/ (Ctrl-C stops)", err=True)
    serve_until_interrupted(server)


finish(app)  # plain usage lines, flags without a type, --version

if __name__ == "__main__":
    app()
