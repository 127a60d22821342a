"""The options every training run has, shared by pre-training and fine-tuning; stored as the run's config.json.

A subclass names its command, adds its own options and may change a default by declaring the field again.
`from_run` reads a run folder's config.json back (keys the class does not know, e.g. the derived `total_steps`,
are ignored), so `--resume` and the tools that open a run use exactly the options it was started with.

The schedule options (epochs, learning rate, weight decay and their schedules) default to None: `with_recipe()`
fills them from the model's registered recipe for the command (train/backbones/recipe.py) when the run starts, and the
filled values are what config.json stores.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

if TYPE_CHECKING:  # torch-free at import: the CLI reads these classes' defaults for its --help
    from smartpretrain.train.runtime.loop import LoopSettings

# Options a recipe fills when a run leaves them unset.
RECIPE_OPTIONS = ("epochs", "lr", "weight_decay", "warmup_epochs", "warmup_start_lr", "final_lr",
                  "final_weight_decay", "grad_clip_norm")

Config = TypeVar("Config", bound="RunConfig")


@dataclass
class RunConfig:
    command: ClassVar[str] = "run"

    shards: list[str]
    out: str = "runs/run"
    model: str = "hivt64"
    history_steps: int | None = None  # None: the model preset's (fine-tuning: the encoder file's first)
    epochs: int | None = None  # None: the recipe's
    max_steps: int | None = None  # caps the run; the schedules span the capped length
    batch_size: int = 32  # scenarios per rank per step
    lr: float | None = None  # peak learning rate; None: the recipe's
    weight_decay: float | None = None  # None: the recipe's
    warmup_steps: int | None = None  # None: `warmup_epochs` of steps
    warmup_epochs: float | None = None  # None: the recipe's (whose None is 5% of the run)
    warmup_start_lr: float | None = None
    final_lr: float | None = None
    final_weight_decay: float | None = None  # None: the recipe's (whose None is a constant decay)
    grad_clip_norm: float | None = None  # None: the recipe's (whose None is no clipping)
    seed: int = 0
    workers: int = 2
    shuffle_buffer: int = 64
    skip_corrupt: bool = False
    cache_dir: str | None = None  # keep remote shards on local disk here (schema/storage/cache.py)
    cache_limit: str | None = None  # the cache's size limit, e.g. "20GB" (None: no limit)
    checkpoint_every: int = 500
    log_every: int = 10
    device: str = "auto"
    precision: str = "auto"  # runtime/precision.py: auto (bf16 on GPUs that support it, else fp32), fp32, bf16, fp16
    compile: bool = False  # torch.compile the trained module
    model_options: dict[str, Any] = field(default_factory=dict)

    def with_recipe(self: Config) -> Config:
        """A copy whose unset schedule options come from the model's recipe for this command."""
        from smartpretrain.train.backbones import recipe

        chosen = recipe(self.model, self.command)
        filled = {name: getattr(chosen, name) for name in RECIPE_OPTIONS if getattr(self, name) is None}
        if self.warmup_steps is not None:  # an explicit step count wins over the recipe's epochs
            filled.pop("warmup_epochs", None)
        return dataclasses.replace(self, **filled)

    def settings(self) -> LoopSettings:
        from smartpretrain.train.runtime.loop import LoopSettings

        missing = [name for name in ("epochs", "lr", "weight_decay") if getattr(self, name) is None]
        if missing:
            raise ValueError(f"{', '.join(missing)} unset: call with_recipe() first")
        return LoopSettings.of(self, self.command)

    @classmethod
    def from_run(cls: type[Config], run: str | Path) -> Config:
        from smartpretrain.train.runtime.run_folder import RunFolder

        stored = RunFolder(run).read_config()
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in stored.items() if k in names})
