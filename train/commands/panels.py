"""Help grouped by concern: a run command's options listed in one section per group (Data, Model, Objective, ...)
instead of one flat list. typer draws `rich_help_panel` only with rich's formatting, which `sp-train` leaves off
(plain help that reads the same in a terminal and a log), so this command class draws the panels itself."""

from __future__ import annotations

from typing import Any

from smartpretrain.schema.cli_help import PlainCommand


class PanelCommand(PlainCommand):
    """A PlainCommand whose --help lists its options per `rich_help_panel` (unpanelled ones first, as Options)."""

    def format_options(self, ctx: Any, formatter: Any) -> None:
        sections: dict[str, list[tuple[str, str]]] = {}
        for param in self.get_params(ctx):
            record = param.get_help_record(ctx)
            if record is not None:
                sections.setdefault(getattr(param, "rich_help_panel", None) or "Options", []).append(record)
        for title, rows in sections.items():
            with formatter.section(title):
                formatter.write_dl(rows)
