"""A pre-training objective as one object: what the CLI, the run config, pre-training and export need to know of it.

An objective package (train/ssl/ = SmartPretrain, train/mae/ = Forecast-MAE's MAE, or any installed distribution
through the `smartpretrain.objectives` entry point: train/runtime/objectives.py) exports one `ObjectivePlugin` as
`OBJECTIVE`. The object is light: its hooks import what they build when they are called, so `sp-train --help`
lists every objective and its options without importing torch. Generic code asks the plug-in instead of
branching on an objective's name:

- `options`: its own options (name, type, default, help; the CLI's `--flags`, a run.toml's `[objective]` keys and
  config.json's keys), resolved with `resolve` (defaults filled, values checked);
- `build_module(backbone, options)`: the module the run trains and checkpoints around the backbone;
- `build_loop(module, options, seed)`: its plug-in of the training loop (train/runtime/objective.py `Objective`);
- `export(module, options, branch, step, total_steps)`: the encoder weights `sp-train export-encoder` writes, and
  the line it prints about them;
- `needs_future`: it trains on futures, so pre-training takes the backbone's `future_steps` from the data;
- `backbone_options`: constructor options it pre-trains every backbone with (under the family's and the run's);
- `accepts` (+ `refusal`): the backbone class it can train ("module:Class"), checked before a run starts.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from smartpretrain.train.runtime.options import Option, OptionError

if TYPE_CHECKING:
    from smartpretrain.train.backbones.base import Backbone
    from smartpretrain.train.runtime.objective import Objective
    from torch import nn

ANY_BACKBONE = "smartpretrain.train.backbones.base:Backbone"
EXPORT_BRANCHES = ("auto", "momentum", "online")  # what `sp-train export-encoder --branch` may ask an objective for


def check_branch(branch: str) -> None:
    if branch not in EXPORT_BRANCHES:
        raise ValueError(f"branch must be 'auto', 'momentum' or 'online', got {branch!r}")


class UnsupportedBackbone(ValueError):
    """The backbone is not one the objective can train (the message names both and what to use instead)."""


@dataclass(frozen=True)
class EncoderExport:
    """What an objective exports from a trained module: the encoder weights and where they came from."""

    state_dict: dict[str, Any]
    branch: str  # "online", "momentum", ...: which copy of the encoder
    ema_init_weight: float  # share of its random initialisation an averaged branch still holds (0: not averaged)
    note: str  # what `sp-train export-encoder` prints after "wrote PATH: "
    warning: str | None = None  # printed on stderr (e.g. a momentum encoder that is still mostly random)


@dataclass(frozen=True)
class ObjectivePlugin:
    name: str
    help: str  # one line for `--objective`'s help
    build_module: Callable[[Backbone, Mapping[str, Any]], nn.Module]
    build_loop: Callable[[nn.Module, Mapping[str, Any], int], Objective]
    export: Callable[[nn.Module, Mapping[str, Any], str, int, int], EncoderExport]
    options: tuple[Option, ...] = ()
    needs_future: bool = False
    backbone_options: Mapping[str, Any] = field(default_factory=dict)
    accepts: str = ANY_BACKBONE  # "module:Class" of the backbones it trains
    refusal: str = ""  # after a refusal: why, and what to use instead ({model} is the refused preset)

    def __post_init__(self) -> None:
        names = [option.name for option in self.options]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"objective {self.name!r} declares {', '.join(repeated)} more than once")
        grouped = tuple(dataclasses.replace(o, group="objective") if o.group != "objective" else o
                        for o in self.options)
        object.__setattr__(self, "options", grouped)

    def option_names(self) -> list[str]:
        return [option.name for option in self.options]

    def defaults(self) -> dict[str, Any]:
        return {option.name: option.default for option in self.options}

    def resolve(self, given: Mapping[str, Any], where: str = "options") -> dict[str, Any]:
        """Every option of the objective: `given` checked (unknown names refused, naming the known ones), the
        others at their defaults."""
        known = {option.name: option for option in self.options}
        unknown = sorted(set(given) - set(known))
        if unknown:
            verb = "is not an option" if len(unknown) == 1 else "are not options"
            raise OptionError(f"{where}: {', '.join(unknown)} {verb} of objective {self.name!r} (its options: "
                              f"{', '.join(known) or 'none'})")
        return {name: option.coerce(given[name], where) if name in given else option.default
                for name, option in known.items()}

    def accepted_type(self) -> type:
        module, _, name = self.accepts.partition(":")
        return getattr(importlib.import_module(module), name)

    def check_backbone(self, backbone: type[Backbone] | Backbone, label: str) -> None:
        """Refuse, before any run, a backbone (or backbone class) this objective cannot train."""
        kind = backbone if isinstance(backbone, type) else type(backbone)
        accepted = self.accepted_type()
        if not issubclass(kind, accepted):
            why = f"; {self.refusal.format(model=label)}" if self.refusal else ""
            raise UnsupportedBackbone(f"--objective {self.name} trains {accepted.__name__} backbones only, and "
                                      f"{label} ({kind.__name__}) is not one{why}")
