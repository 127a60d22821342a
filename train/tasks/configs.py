"""The options of `sp-train pretrain` and `sp-train finetune`, stored as each run's config.json.

Torch-free at import (the methods import what they build), so that the CLI takes its options from these classes:
every default is written once, here, in runtime/run_config.py, or in an objective's plug-in. A pre-training run's
objective is a plug-in (train/runtime/objectives.py); its own options live in `objective_options` here and at the
top level of config.json beside the others, as they always have (`tau`, `tcl`, `mae_lane_mask_ratio`, ...).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from smartpretrain.train.runtime.objective_plugin import ObjectivePlugin
from smartpretrain.train.runtime.objectives import OBJECTIVES, get_objective
from smartpretrain.train.runtime.options import Option, OptionError, option
from smartpretrain.train.runtime.run_config import OUT_HELP, RunConfig

if TYPE_CHECKING:
    from smartpretrain.train.backbones import Backbone
    from smartpretrain.train.runtime.objective import Objective
    from torch import nn

DEFAULT_OBJECTIVE = "smartpretrain"
DEFAULT_PROBE_SCENARIOS = 128  # held-out scenarios the probes read
DEFAULT_PROBE_BATCH = 32  # scenarios per retrieval batch: its candidates, so its chance level


@dataclass
class PretrainConfig(RunConfig):
    """Every option of a pre-training run (the shared ones in RunConfig)."""

    command: ClassVar[str] = "pretrain"

    out: str = option("runs/pretrain", help=OUT_HELP, group="runtime", resumable=True)
    weights: list[float] | None = option(
        None, help="One weight per --shards (share of each epoch's samples); default: mix by size.", group="data",
        flag="--weight", minimum=0)
    # Which pre-training (a registered objective: SmartPretrain's TCL + TRL on window pairs by default) and its own
    # options (None or missing ones: the objective's defaults).
    objective: str = option(DEFAULT_OBJECTIVE, help="The pre-training objective (listed below with its options).",
                            group="objective")
    objective_options: dict[str, Any] = dataclasses.field(default_factory=dict)
    # Representation probes of the online encoder on a fixed held-out set (train/probe/): at step 0, every
    # `probe_every` steps and at the end, into metrics.csv and TensorBoard; 0 = off.
    probe_every: int = option(
        0, help="Probe the online encoder (as `sp-train probe`) at step 0, every N steps and at the end, into "
        "metrics.csv and TensorBoard (probe/...); 0 = off.", group="probes", minimum=0, resumable=True)
    probe_shards: list[str] | None = option(
        None, help="Held-out shards the probes read (repeatable; not the training shards).", group="probes",
        resumable=True)
    probe_scenarios: int = option(DEFAULT_PROBE_SCENARIOS, help="Held-out scenarios the probes read.",
                                  group="probes", minimum=2, resumable=True)
    probe_batch_size: int = option(
        DEFAULT_PROBE_BATCH, help="Scenarios per retrieval batch of the probes (its candidates: it sets chance).",
        group="probes", minimum=2, resumable=True)

    def plugin(self) -> ObjectivePlugin:
        return get_objective(self.objective)

    def run_options(self) -> tuple[Option, ...]:
        return (*self.options(), *self.plugin().options)

    def objective_settings(self) -> dict[str, Any]:
        """Every option of the run's objective: the given ones checked, the others at their defaults."""
        return self.plugin().resolve(self.objective_options, where=f"--objective {self.objective}")

    def with_objective(self) -> PretrainConfig:
        """A copy whose objective options are all filled (what config.json stores)."""
        return dataclasses.replace(self, objective_options=self.objective_settings())

    def backbone(self) -> Backbone:
        """The backbone the run pre-trains: the objective's options for it, then the family's, then the run's."""
        from smartpretrain.train.backbones import build
        from smartpretrain.train.backbones.registry import pretrain_options

        options = {**self.plugin().backbone_options, **pretrain_options(self.model), **self.model_options}
        if self.history_steps is not None:
            options["history_steps"] = self.history_steps
        return build(self.model, **options)

    def check_backbone(self) -> None:
        """Refuse, before any run, a backbone the objective cannot train (from the family's class when its factory
        is one, else by building the backbone once)."""
        from smartpretrain.train.backbones.registry import family

        factory = family(self.model).factory
        self.plugin().check_backbone(factory if isinstance(factory, type) else self.backbone(), self.model)

    def trained_module(self, backbone: Backbone) -> nn.Module:
        """What the run trains around `backbone` (what checkpoints hold): the objective's module."""
        plugin = self.plugin()
        plugin.check_backbone(backbone, self.model)
        return plugin.build_module(backbone, self.objective_settings())

    def plug_in(self, model: nn.Module) -> Objective:
        """The loop's objective for `model` (from `trained_module()`)."""
        return self.plugin().build_loop(model, self.objective_settings(), self.seed)

    def stored(self) -> dict[str, Any]:
        """config.json: every option at the top level, the objective's right after `objective`."""
        flat: dict[str, Any] = {}
        for key, value in dataclasses.asdict(self).items():
            if key == "objective_options":
                continue
            flat[key] = value
            if key == "objective":
                flat.update(self.objective_settings())
        return flat

    @classmethod
    def from_options(cls, values: Mapping[str, Any], where: str = "options", *, strict: bool = True,
                     warn: Callable[[str], None] | None = None) -> PretrainConfig:
        """As RunConfig's, with the objective's own options routed into `objective_options`; options of another
        registered objective are ignored (config.json of runs before objectives were plug-ins holds both
        objectives' options), naming them to `warn`."""
        values = dict(values)
        if "objective_options" in values:  # a mapping of the dataclass itself (asdict)
            values.update(values.pop("objective_options") or {})
        name = values.get("objective", DEFAULT_OBJECTIVE)
        if not isinstance(name, str) or name not in OBJECTIVES:
            raise OptionError(f"{where}: objective must be one of {', '.join(OBJECTIVES.names())}, got {name!r}")
        own = set(get_objective(name).option_names())
        others = {o for plugin in OBJECTIVES if plugin.name != name for o in plugin.option_names()} - own
        chosen = {k: values.pop(k) for k in list(values) if k in own}
        ignored = sorted(k for k in values if k in others)
        for key in ignored:
            del values[key]
        if ignored and warn is not None:
            warn(f"{where}: {', '.join(ignored)} {'is an option' if len(ignored) == 1 else 'are options'} of another "
                 f"objective, not of {name}: ignored")
        config = super().from_options(values, where, strict=strict)
        config.objective_options = get_objective(name).resolve(chosen, where)
        return config


@dataclass
class FinetuneConfig(RunConfig):
    """Every option of a fine-tuning run (the shared ones in RunConfig); unset schedule options come from the
    model's fine-tuning recipe (HiVT's: 64 epochs, AdamW 5e-4, weight decay 1e-4, cosine without warm-up)."""

    command: ClassVar[str] = "finetune"

    out: str = option("runs/finetune", help=OUT_HELP, group="runtime", resumable=True)
    model: str = option("hivt64", help="Backbone preset (the encoder file's, when --init).", group="model")
    history_steps: int | None = option(None, help="History steps (default: the encoder file's, else the preset's).",
                                       group="model", minimum=1)
    seed: int = option(0, help="Seed of the shard order and the initialisation.", group="runtime", minimum=0)
    init: str | None = option(
        None, help="Encoder weights from `sp-train export-encoder`; without it the model trains from scratch.",
        group="model")
    future_steps: int | None = option(
        None, help="Predicted steps (default: the data's steps after the current step: AV1 30, AV2 60, WOMD 80).",
        group="model", minimum=1)
