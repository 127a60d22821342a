"""The options every training run has, shared by pre-training and fine-tuning; stored as the run's config.json.

A subclass names its command, adds its own options and may change a default by declaring the field again.
`from_run` reads a run folder's config.json back (keys the class does not know, e.g. the derived `total_steps`,
are ignored), so `--resume` and the tools that open a run use exactly the options it was started with.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from .loop import LoopSettings
from .run_folder import RunFolder

Config = TypeVar("Config", bound="RunConfig")


@dataclass
class RunConfig:
    command: ClassVar[str] = "run"

    shards: list[str]
    out: str = "runs/run"
    model: str = "hivt64"
    history_steps: int | None = None  # None: the model preset's (fine-tuning: the encoder file's first)
    epochs: int = 1
    max_steps: int | None = None  # caps the run; the schedules span the capped length
    batch_size: int = 32  # scenarios per rank per step
    lr: float = 5e-4
    weight_decay: float = 1e-4
    warmup_steps: int | None = None  # None: 5% of the run
    seed: int = 0
    workers: int = 2
    shuffle_buffer: int = 64
    skip_corrupt: bool = False
    checkpoint_every: int = 500
    log_every: int = 10
    device: str = "auto"
    model_options: dict[str, Any] = field(default_factory=dict)

    def settings(self) -> LoopSettings:
        return LoopSettings.of(self, self.command)

    @classmethod
    def from_run(cls: type[Config], run: str | Path) -> Config:
        stored = RunFolder(run).read_config()
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in stored.items() if k in names})
