"""`sp-shards index`, `mirror`, `serve`: publish shard sets, copy them from wherever they are, share them over HTTP."""

from __future__ import annotations

from pathlib import Path

import typer
from smartpretrain.schema.cli_common import INPUT_ERRORS, SETS_HELP, app, fail, output_dir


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
        raise fail(f"{root}: not a folder")
    output_dir(root, "DIR")
    try:
        path, index, problems = write_index(root)
    except OSError as exc:
        raise fail(exc) from exc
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
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar (retries are still said, one line "
                                                            "each)."),
) -> None:
    """Download shard sets with every check (manifest, each record against index_sha256, each shard's size and
    sha256, each member against member_sha256), resumably: files land under temp names and are renamed when
    checked, the manifest last; a rerun keeps the shards already verified and fetches the rest. A set folder
    holding files its manifest does not list is refused, naming them. Transport errors are retried for
    SP_RETRY_BUDGET_S seconds (default 60; schema/SERVING.md)."""
    from smartpretrain.schema.mirror import MirroredSet
    from smartpretrain.schema.mirror import mirror as mirror_sets

    output_dir(dest, "DIR")
    failed = 0

    def report(result: MirroredSet) -> None:
        nonlocal failed
        for failure in [*result.failures, *([result.refused] if result.refused else [])]:
            typer.echo(f"FAIL {failure}", err=True)
        failed += len(result.failures) + (result.refused is not None)
        if result.refused is not None:
            state = "NOT MIRRORED (see FAIL above)"
        else:
            state = "complete" if result.complete else f"INCOMPLETE ({len(result.failures)} shard(s) failed; rerun)"
        typer.echo(f"{result.name}: {result.fetched} shard(s) fetched, {result.kept} kept -> {result.folder} "
                   f"[{state}]")

    try:
        mirror_sets(source, dest, select=select, jobs=jobs, progress=not quiet, on_set=report)
    except INPUT_ERRORS as exc:
        raise fail(exc) from exc
    if failed:
        raise typer.Exit(1)


@app.command()
def serve(
    root: Path = typer.Argument(Path("shards"), help="Folder to serve (its files only, no listings)."),
    port: int = typer.Option(8000, help="TCP port (0: any free port)."),
    host: str = typer.Option("127.0.0.1", help="Address to bind (0.0.0.0 to share on the network)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No request log."),
    idle_timeout: float = typer.Option(60.0, "--idle-timeout", min=0.001, metavar="SECONDS",
                                       help="Close a connection silent for this long (waiting for a request, or "
                                            "for the client to take bytes)."),
) -> None:
    """Serve a shard tree over HTTP for a quick share: Range requests (206/416), no directory traversal, immutable
    caching for shards; GET / (and /index.json) lists the sets. Idle connections are closed after --idle-timeout,
    request paths over 2048 characters get 414. For production see schema/SERVING.md (nginx, object stores)."""
    from smartpretrain.schema.serve import make_server, serve_until_interrupted

    try:
        server = make_server(root, host, port, quiet, idle_timeout)
    except OSError as exc:
        raise fail(str(exc)) from exc
    bound_host, bound_port = server.server_address[:2]
    typer.echo(f"serving {root} at http://{bound_host}:{bound_port}/ (Ctrl-C stops)", err=True)
    serve_until_interrupted(server)
