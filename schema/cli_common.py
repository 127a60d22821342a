"""What every `sp-shards` command shares: the typer app they register on, the errors they turn into one line, and
the output-folder check made before any work."""

from __future__ import annotations

from pathlib import Path

import typer
from smartpretrain.schema.codec import DecodeError
from smartpretrain.schema.extras import missing_extra
from smartpretrain.schema.manifest import ManifestError
from smartpretrain.schema.setio import OutputError, describe_os_error, ensure_output_dir
from smartpretrain.schema.shardfile import ShardError
from smartpretrain.schema.storage import RemoteError
from smartpretrain.schema.versioning import SchemaVersionError

app = typer.Typer(help="Inspect and manage SmartPretrain shard sets (schema/SCHEMA.md): ls, dump, validate, stats, "
                       "show, merge, filter, split, check-leakage, index, mirror, serve (schema/SERVING.md).",
                  no_args_is_help=True, add_completion=False)
# What a damaged, mismatched or foreign input raises: every command turns these into `error: ...`, exit 1.
INPUT_ERRORS = (ManifestError, ShardError, DecodeError, SchemaVersionError, OSError)


def fail(message: str | Exception, code: int = 1) -> typer.Exit:
    """`error: ...` on stderr (an OSError in words: path and reason) and the exit to raise."""
    if isinstance(message, OSError) and not isinstance(message, RemoteError):  # a RemoteError names its URL
        message = describe_os_error(message)
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def needs_extra(exc: ImportError, extra: str, what: str) -> typer.Exit:
    """`error: ... needs the [extra] extra ...` for an optional package that is not installed; other import errors
    (bugs) are raised as they are."""
    problem = missing_extra(exc, extra, what)
    if problem is None:
        raise exc
    return fail(problem)


def output_dir(path: Path, option: str, shown: Path | None = None) -> None:
    """Refuse, in one line, an output folder (of the file `shown`) that cannot be written, before doing any work."""
    try:
        ensure_output_dir(path, option, shown)
    except OutputError as exc:
        raise fail(str(exc)) from exc


# Where a command reads shard sets from: a path, or a URL (typer's Path would fold the `//` of a URL).
SETS_HELP = ("A shard-set folder, a manifest, or a folder above them; or an http(s)://, s3:// or gs:// URL of one, "
             "or of a root with index.json (URL#dataset/split selects sets).")
