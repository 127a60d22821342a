"""SmartPretrain's objectives around any backbone: the wrapper, TCL, TRL, the momentum branch, the two variants; and
the registered objective `smartpretrain` (plugin.py: its options, how a run builds, trains and exports it)."""

from smartpretrain.train.ssl.plugin import OBJECTIVE

__all__ = ["OBJECTIVE"]
