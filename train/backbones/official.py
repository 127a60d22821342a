"""How an official checkpoint of a family becomes this project's weights (`sp-train import-checkpoint`).

A family that can load its authors' checkpoints exports `OFFICIAL_CHECKPOINT` (an `OfficialCheckpoint`) from its
`official.py`: which preset and model options (always `parity=official`: only then do the parameter shapes equal
the official ones) build the matching network, and the name mapping from the official state dict to this
project's. The mapping is data about the two codebases, tested against the golden files' official-named weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

StateDict = dict[str, torch.Tensor]


@dataclass(frozen=True)
class OfficialCheckpoint:
    family: str
    preset: str  # the preset whose official-parity build has the official shapes
    to_project: Callable[[StateDict], StateDict]  # official names/layouts -> this project's
    model_options: dict[str, Any] = field(default_factory=lambda: {"parity": "official"})
    description: str = ""  # which checkpoints these are (the official repository, its released files)
