"""The `sp-train` console script: training, or one line naming the [train] extra when it is not installed."""

from __future__ import annotations

from smartpretrain.schema.extras import run_console


def _app():
    from smartpretrain.train.cli import app

    return app


def main() -> None:
    run_console("sp-train", "train", _app)
