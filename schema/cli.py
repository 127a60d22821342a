"""`sp-shards`: list, dump, validate, describe, draw, merge, derive, leak-check, index, mirror and serve shard sets.

Each command's logic lives in its own module (stats, show, merge, select, leakage, mirror, serve; reading through
shardset.ShardSet, so every command that reads sets takes local paths and URLs alike). The commands' option
parsing and printing is in cli_inspect.py (ls, dump, validate, stats, show), cli_derive.py (merge, filter, split,
check-leakage) and cli_share.py (index, mirror, serve), all registered on the one app of cli_common.py, which also
maps errors to one clear line on stderr and an exit code.
"""

from __future__ import annotations

from smartpretrain.schema import cli_derive, cli_inspect, cli_share  # noqa: F401 - importing registers the commands
from smartpretrain.schema.cli_common import app
from smartpretrain.schema.cli_help import finish

# --help lists the commands in this order: reading first, then deriving, then sharing.
ORDER = ("ls", "dump", "validate", "stats", "show", "merge", "filter", "split", "check-leakage", "index", "mirror",
         "serve")
app.registered_commands.sort(key=lambda info: ORDER.index(info.name or info.callback.__name__.replace("_", "-")))
finish(app)  # plain usage lines, flags without a type, --version

if __name__ == "__main__":
    app()
