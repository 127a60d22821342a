"""The options every training run has, shared by pre-training and fine-tuning; stored as the run's config.json.

Each field is an option (runtime/options.py `option`): its default, help and group (data, model, optimiser,
runtime) are declared here once, and the CLI, `--config` files and config.json are read against them. A subclass
names its command, adds its own options and may change a default or a help text by declaring the field again.

config.json holds every option at its top level (flat, as every earlier run folder does) plus what the run derived
(`total_steps`, ...). `from_options` reads such a flat mapping back (derived keys ignored), so `--resume`, the tools
that open a run and `--config RUN/config.json` use exactly the options it was started with.

The schedule options (epochs, learning rate, weight decay and their schedules, gradient clipping) default to None:
`with_recipe()` fills them from the model's registered recipe for the command (train/backbones/recipe.py) when the
run starts, and the filled values are what config.json stores.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from smartpretrain.train.runtime.options import Option, OptionError, option, options_of
from smartpretrain.train.runtime.precision_modes import PRECISIONS

if TYPE_CHECKING:  # torch-free at import: the CLI reads these classes' defaults for its --help
    from smartpretrain.train.runtime.loop_settings import LoopSettings

# Options a recipe fills when a run leaves them unset.
RECIPE_OPTIONS = ("epochs", "lr", "weight_decay", "warmup_epochs", "warmup_start_lr", "final_lr",
                  "final_weight_decay", "grad_clip_norm")
# What a run writes into config.json beside its options (derived when it starts): ignored when read back.
DERIVED_KEYS = frozenset({"command", "total_steps", "steps_per_epoch", "world_size", "precision_used",
                          "init_report"})
OUT_HELP = "Run folder (config, environment, metrics.csv, checkpoints)."
NONFINITE_ACTIONS = ("stop", "skip")  # --on-nonfinite (runtime/nonfinite.py)
SHARDS_HELP = ("Shard set: a folder (searched for manifest.json), a manifest path or an http(s)/s3/gs URL. Repeat "
               "to mix several sets (all shuffled together).")

Config = TypeVar("Config", bound="RunConfig")


def parse_model_options(items: list[str] | None) -> dict[str, Any]:
    """["lane_spacing_m=5", "name=x"] → {"lane_spacing_m": 5, "name": "x"} (values read as JSON when they parse)."""
    import json

    options: dict[str, Any] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise OptionError(f"--model-option: {item!r} is not KEY=VALUE")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def _schedule(default: Any, help: str, minimum: float | None = 0) -> Any:
    return option(default, help=help, group="optimiser", minimum=minimum)


@dataclass
class RunConfig:
    command: ClassVar[str] = "run"

    # --shards may be given again on --resume (the sets moved): the checkpoint's shard-set digests decide
    shards: list[str] = option(help=SHARDS_HELP, group="data", flag="--shards", resumable=True)
    out: str = option("runs/run", help=OUT_HELP, group="runtime", resumable=True)
    model: str = option("hivt64", help="Backbone preset, e.g. hivt64, qcnet32 (`sp-train models`).", group="model")
    history_steps: int | None = option(None, help="Window length H in steps (default: the model preset's, HiVT 20).",
                                       group="model", minimum=1)
    epochs: int | None = _schedule(None, "Epochs over the shards (default: the model's recipe).", minimum=1)
    max_steps: int | None = _schedule(None, "Cap the run at this many steps (schedules span it).", minimum=1)
    batch_size: int = _schedule(32, "Scenarios per step per process.", minimum=1)
    lr: float | None = _schedule(None, "AdamW peak learning rate (default: the model's recipe).")
    weight_decay: float | None = _schedule(
        None, "AdamW weight decay, never on norms, biases, embeddings (default: the model's recipe).")
    warmup_steps: int | None = _schedule(None, "Linear warm-up steps (overrides --warmup-epochs).")
    warmup_epochs: float | None = _schedule(
        None, "Warm-up length in epochs (default: the recipe's; its default is 5% of the run).")
    warmup_start_lr: float | None = _schedule(None, "Learning rate at the first warm-up step.")
    final_lr: float | None = _schedule(None, "Learning rate the cosine ends at.")
    final_weight_decay: float | None = _schedule(
        None, "Ramp the weight decay linearly to this over the run (decay group only).")
    grad_clip_norm: float | None = _schedule(
        None, "Clip the gradients' total L2 norm to this (default: the model's recipe; most clip nothing).")
    seed: int = option(0, help="Seed of the shard order, the window draws and the weights.", group="runtime",
                       minimum=0)
    workers: int = option(2, help="DataLoader worker processes per rank.", group="data", minimum=0, resumable=True)
    shuffle_buffer: int = option(64, help="Samples shuffled together within the epoch order.", group="data",
                                 minimum=1)
    skip_corrupt: bool = option(False, help="Skip and count corrupt samples.", group="data", resumable=True)
    cache_dir: str | None = option(
        None, help="Keep shards read from http/s3/gs in this local folder (verified, shared by the ranks and workers "
        "of a machine, least recently used evicted over --cache-limit): later epochs read no byte from the "
        "server.", group="data", resumable=True)
    cache_limit: str | None = option(
        None, help="Size limit of --cache-dir, e.g. 20GB or 512MiB (default: no limit). Size it to the remote sets "
        "to never read a shard twice.", group="data", resumable=True)
    checkpoint_every: int = option(500, help="Checkpoint every N steps (and at the end).", group="runtime",
                                   minimum=1, resumable=True)
    log_every: int = option(10, help="Log a metrics row every N steps.", group="runtime", minimum=1,
                            resumable=True)
    on_nonfinite: str = option(
        "stop", help="A step whose loss or gradients are not finite (NaN, inf): stop the run there, naming the step "
        "and its scenarios, or skip its update (no weight changes; counted, named in summary.json) and go on.",
        group="runtime", choices=NONFINITE_ACTIONS, resumable=True)
    device: str = option("auto", help="auto (GPU if any), cpu or cuda.", group="runtime", resumable=True)
    precision: str = option(
        "auto", help="auto (bf16 on a GPU that supports it, fp32 on the CPU), fp32, bf16 or fp16 (with a gradient "
        "scaler). Autocast for the forward pass; losses and normalisation statistics stay fp32; TF32 matmuls on "
        "Ampere+.", group="runtime", choices=PRECISIONS)
    compile: bool = option(False, help="torch.compile the trained module (dynamic shapes; first steps compile).",
                           group="runtime", resumable=True)
    model_options: dict[str, Any] = option(
        help="Backbone constructor option KEY=VALUE, repeatable (e.g. lane_spacing_m=5, dropout=0.0); values are "
        "read as JSON when they parse, else as strings.", group="model", flag="--model-option",
        cli_type=list[str], parse=parse_model_options, default_factory=dict)

    def __post_init__(self) -> None:
        """A config built in code is checked as the CLI and config files check theirs (bounds, choices)."""
        for item in self.options():
            value = getattr(self, item.name)
            item.check_bounds(value, f"sp-train {self.command} options")
            if item.choices and value is not None and value not in item.choices:
                raise OptionError(f"sp-train {self.command} options: {item.name} must be one of "
                                  f"{', '.join(item.choices)}, got {value!r}")

    @classmethod
    def options(cls) -> tuple[Option, ...]:
        """This command's options, in declaration order (the CLI and config files are read against them)."""
        return options_of(cls)

    def run_options(self) -> tuple[Option, ...]:
        """Every option of this run (a pre-training run adds its objective's)."""
        return self.options()

    def resumed_in(self: Config, resume: str | Path) -> Config:
        """A copy that writes into the run folder of `resume` (a folder or one of its checkpoints), wherever its
        config.json says the run was started: a copied or moved run is resumed where it is now."""
        from smartpretrain.train.runtime.run_folder import run_folder_of

        return dataclasses.replace(self, out=str(run_folder_of(resume)))

    def check_resume(self, stored_now: Mapping[str, Any]) -> None:
        """Refuse to resume the run in `out` (with checkpoints) with options other than its config.json's, except
        the resumable ones; `stored_now` is what this invocation would store (runtime/resume_check.py)."""
        from smartpretrain.train.runtime.resume_check import check_resumed_options
        from smartpretrain.train.runtime.run_folder import RunFolder

        folder = RunFolder(self.out)
        if folder.has_checkpoint():
            check_resumed_options(folder.read_config(), stored_now, self.run_options(), self.out)

    def with_recipe(self: Config) -> Config:
        """A copy whose unset schedule options come from the model's recipe for this command."""
        from smartpretrain.train.backbones import recipe

        chosen = recipe(self.model, self.command)
        filled = {name: getattr(chosen, name) for name in RECIPE_OPTIONS if getattr(self, name) is None}
        if self.warmup_steps is not None:  # an explicit step count wins over the recipe's epochs
            filled.pop("warmup_epochs", None)
        return dataclasses.replace(self, **filled)

    def settings(self) -> LoopSettings:
        from smartpretrain.train.runtime.loop_settings import LoopSettings

        missing = [name for name in ("epochs", "lr", "weight_decay") if getattr(self, name) is None]
        if missing:
            raise ValueError(f"{', '.join(missing)} unset: call with_recipe() first")
        return LoopSettings.of(self, self.command)

    def stored(self) -> dict[str, Any]:
        """Every option at the top level: what config.json holds (the run adds what it derived)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_options(cls: type[Config], values: Mapping[str, Any], where: str = "options", *, strict: bool = True,
                     warn: Callable[[str], None] | None = None) -> Config:
        """A config from a flat mapping of option values (a config.json, a run.toml flattened, CLI flags): values
        checked against their options, derived keys ignored; an unknown key is an error naming it (`strict`) or
        ignored (a stored run's config.json: a key an older version wrote must not stop its resume). `warn` hears
        of keys that are ignored although they are options of something else (another objective's)."""
        command = values.get("command")
        if command is not None and command != cls.command:
            raise OptionError(f"{where} is the config of a {command!r} run, not of {cls.command!r}")
        table = {o.name: o for o in cls.options()}
        unknown = sorted(set(values) - set(table) - DERIVED_KEYS)
        if unknown and strict:
            raise OptionError(f"{where}: unknown option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} for "
                              f"sp-train {cls.command}")
        if "shards" not in values:
            raise OptionError(f"{where}: no shards (give at least one --shards)")
        return cls(**{k: table[k].coerce(v, where) for k, v in values.items() if k in table})

    @classmethod
    def from_run(cls: type[Config], run: str | Path) -> Config:
        from smartpretrain.train.runtime.run_folder import RunFolder

        return cls.from_options(RunFolder(run).read_config(), where=f"{Path(run) / 'config.json'}", strict=False)
