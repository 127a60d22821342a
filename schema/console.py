"""The `sp-shards` console script: the shard tools, or one line naming the [cli] extra when it is not installed."""

from __future__ import annotations

from smartpretrain.schema.extras import run_console


def _app():
    from smartpretrain.schema.cli import app

    return app


def main() -> None:
    run_console("sp-shards", "cli", _app)
