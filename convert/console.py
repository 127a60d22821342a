"""The `sp-convert` console script: the converters, or one line naming the [convert] extra when it is absent, or
one line naming a dataset plug-in that cannot be loaded (a broken package installed beside this one)."""

from __future__ import annotations

import sys

from smartpretrain.schema.extras import run_console
from smartpretrain.schema.plugins import PluginError


def _app():
    try:
        from smartpretrain.convert.cli import app
    except PluginError as exc:
        sys.stderr.write(f"error: {exc}\n")
        raise SystemExit(2) from None
    return app


def main() -> None:
    run_console("sp-convert", "convert", _app)
