"""The `sp-convert` console script: the converters, or one line naming the [convert] extra when it is absent."""

from __future__ import annotations

from smartpretrain.schema.extras import run_console


def _app():
    from smartpretrain.convert.cli import app

    return app


def main() -> None:
    run_console("sp-convert", "convert", _app)
