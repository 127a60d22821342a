"""A run's options from a file: `sp-train pretrain|finetune --config run.toml` (or a run folder's config.json).

A TOML file groups the options by concern, one table per group, with the option names of config.json (the CLI
flags without their dashes):

    [data]
    shards = ["shards/argoverse2/train", "shards/waymo/training"]
    workers = 4
    [model]
    model = "qcnet32"
    model_options = { dropout = 0.0 }
    [objective]
    objective = "smartpretrain"
    tau = 0.1
    [optimiser]
    epochs = 32
    [runtime]
    out = "runs/qcnet32"

Options may also stand at the top level (a flat file), which is how config.json holds them: a run folder's
config.json given back as `--config` repeats the run (what the run derived, e.g. `total_steps`, is ignored). An
option in another group's table is refused with the table it belongs to, an unknown one with its name.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType
from typing import Any

from smartpretrain.train.runtime.options import GROUPS, Option, OptionError


def _toml(path: Path) -> ModuleType:
    """Python's TOML reader (3.11+), or the tomli package it came from on 3.10."""
    try:
        import tomllib
    except ModuleNotFoundError:
        try:
            import tomli as tomllib  # type: ignore[no-redef]
        except ModuleNotFoundError:
            raise OptionError(f"{path}: reading TOML needs Python 3.11 or the tomli package (pip install tomli); "
                              f"or give a JSON config") from None
    return tomllib


def read_config_file(path: Path | str, options: Iterable[Option]) -> dict[str, Any]:
    """The flat {option name: value} of a TOML (grouped or flat) or JSON (config.json) file; `options` are the
    command's, its objectives' included (their groups are checked)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise OptionError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    reader = json if path.suffix == ".json" else _toml(path)
    try:
        top = reader.loads(text)
    except (json.JSONDecodeError, getattr(reader, "TOMLDecodeError", json.JSONDecodeError)) as exc:
        kind = "JSON" if path.suffix == ".json" else "TOML"
        raise OptionError(f"{path}: not valid {kind} ({exc})") from None
    if not isinstance(top, dict):
        raise OptionError(f"{path}: expected a table of options, got {type(top).__name__}")
    group_of = {option.name: option.group for option in options}
    flat: dict[str, Any] = {}
    for key, value in top.items():
        if key in GROUPS and isinstance(value, dict):
            for name, inner in value.items():
                belongs = group_of.get(name)
                if belongs is not None and belongs != key:
                    raise OptionError(f"{path}: {name} is in [{key}]; it belongs in [{belongs}]")
                _put(flat, name, inner, path)
        else:
            _put(flat, key, value, path)
    return flat


def _put(flat: dict[str, Any], name: str, value: Any, path: Path) -> None:
    if name in flat:
        raise OptionError(f"{path}: {name} is given twice")
    flat[name] = value
