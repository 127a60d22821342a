"""`sp-shards`: list, dump and validate shard sets (for users of the shards, in any language)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer
from tqdm import tqdm

from .codec import DecodeError, decode
from .manifest import ManifestError, find_manifests, load_manifest
from .scenario import ARRAY_FIELDS, Scenario
from .shards import ShardError, iter_scenarios, iter_shard, read_shard_bytes
from .validate import ValidationError, validate
from .versioning import SchemaVersionError

app = typer.Typer(help="Inspect SmartPretrain shard sets: list them, dump scenarios as JSON, validate them.",
                  no_args_is_help=True, add_completion=False)


def _fail(message: str, code: int = 1) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


@app.command("ls")
def ls(root: Path = typer.Argument(Path("shards"), help="A shard-set folder, a manifest, or a folder above them.")
       ) -> None:
    """One line per shard set: dataset/split, scenarios, skipped, shards, size, schema version, codec."""
    try:
        manifests = find_manifests(root)
    except ManifestError as exc:
        raise _fail(str(exc)) from exc
    header = f"{'set':<28} {'scenarios':>9} {'skipped':>7} {'shards':>6} {'MiB':>9}  schema  codec        path"
    typer.echo(header)
    for path in manifests:
        try:
            m = load_manifest(path)
        except (ManifestError, SchemaVersionError) as exc:
            typer.echo(f"{'?':<28} {path}: {exc}")
            continue
        size = sum(s["bytes"] for s in m["shards"]) / 2**20
        name = f"{m['dataset']}/{m['split']}" + ("" if m.get("complete", True) else " (incomplete)")
        typer.echo(f"{name:<28} {m['counts']['written']:>9} {m['counts']['skipped']:>7} {len(m['shards']):>6} "
                   f"{size:>9.2f}  {m['schema_version']:<7} {m['codec']:<12} {path.parent}")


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


def _iter_any(path: Path):  # noqa: ANN202 - generator of (key, Scenario)
    """A bare .tar shard (no manifest, no checksum) or anything iter_scenarios accepts."""
    if path.suffix == ".tar" and path.is_file():
        for key, blob in iter_shard(path, path.read_bytes()):
            yield key, decode(blob)
    else:
        for sample in iter_scenarios(path):
            yield sample.key, sample.scenario


@app.command()
def dump(
    path: Path = typer.Argument(..., help="A shard (.tar), a manifest, or a folder of shard sets."),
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
    except (ManifestError, ShardError, DecodeError, SchemaVersionError) as exc:
        raise _fail(str(exc)) from exc
    if wanted and printed < len(wanted):
        raise _fail(f"scenario(s) not found under {path}: {', '.join(sorted(wanted))}")


@app.command("validate")
def validate_cmd(
    path: Path = typer.Argument(Path("shards"), help="A manifest, shard-set folder, or a folder above them."),
) -> None:
    """Check every shard's size and sha256 against its manifest, decode and validate() every sample."""
    try:
        manifests = find_manifests(path)
    except ManifestError as exc:
        raise _fail(str(exc)) from exc
    failures: list[str] = []
    checked = 0
    for manifest_path in manifests:
        try:
            manifest = load_manifest(manifest_path)
        except (ManifestError, SchemaVersionError) as exc:
            failures.append(str(exc))
            continue
        root = manifest_path.parent
        listed = {s["path"] for s in manifest["shards"]}
        for extra in sorted(p.name for p in root.glob("*.tar") if p.name not in listed):
            failures.append(f"{root / extra}: shard not listed in {manifest_path.name}")
        for entry in tqdm(manifest["shards"], desc=f"{manifest['dataset']}/{manifest['split']}", unit="shard"):
            shard = root / entry["path"]
            try:
                count = 0
                for key, blob in iter_shard(shard, read_shard_bytes(shard, entry)):
                    count += 1
                    try:
                        sc = decode(blob)
                        validate(sc)
                        if (sc.dataset, sc.split) != (manifest["dataset"], manifest["split"]):
                            raise ValueError(f"sample says {sc.dataset}/{sc.split}, manifest "
                                             f"{manifest['dataset']}/{manifest['split']}")
                    except (DecodeError, ValidationError, SchemaVersionError, ValueError) as exc:
                        failures.append(f"{shard}: {key}: {exc}")
                if count != entry["count"]:
                    failures.append(f"{shard}: {count} samples, manifest says {entry['count']}")
                checked += count
            except ShardError as exc:
                failures.append(str(exc))
    for failure in failures:
        typer.echo(f"FAIL {failure}", err=True)
    typer.echo(f"{checked} scenarios in {len(manifests)} shard set(s) checked, {len(failures)} failure(s)")
    if failures:
        raise typer.Exit(1)


if __name__ == "__main__":
    app()
