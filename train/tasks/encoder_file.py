"""The encoder file `sp-train export-encoder` writes and fine-tuning reads, and loading it into a fresh backbone.

The file is a plain dict (loads with `weights_only=True`): the model name and options it belongs to, which
objective and branch it came from, and the state dict of the weights `encode` uses. Loading reports missing and
unexpected keys (a decoder is expected to be missing: fine-tuning trains it fresh) and refuses a shape mismatch
with the names.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from smartpretrain.train.backbones import Backbone
from smartpretrain.train.runtime.run_folder import RunFolderError, load_tensors

ENCODER_FORMAT = "smartpretrain.encoder"
ENCODER_FILE = "encoder.pt"  # its name inside a folder (`sp-train import-checkpoint`'s run folders)


class EncoderFileError(RunFolderError, ValueError):
    """An encoder file that cannot be read or does not fit the backbone; the message names the file and why (a
    RunFolderError: one CLI line; a ValueError, as these errors always were)."""


@dataclass
class LoadReport:
    loaded: list[str]
    missing: list[str]  # backbone weights the file does not have (e.g. the decoder: trained fresh)
    unexpected: list[str]  # weights in the file the backbone does not have


def write_encoder(payload: dict[str, Any], out: Path | str) -> Path:
    """Write `payload` to `out` through a temporary name: a crash never leaves a file that looks complete."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, out)
    return out


def read_encoder(path: Path | str) -> dict:
    """An encoder file, or a folder holding one as ENCODER_FILE (what `sp-train import-checkpoint` writes); a
    missing, truncated or foreign file is a RunFolderError naming it."""
    path = Path(path)
    if path.is_dir():
        if not (path / ENCODER_FILE).is_file():
            raise EncoderFileError(f"{path}: a folder without {ENCODER_FILE}; give an encoder file from `sp-train "
                                 f"export-encoder` or a folder from `sp-train import-checkpoint`")
        path = path / ENCODER_FILE
    if not path.is_file():
        raise EncoderFileError(f"{path}: no encoder file there")
    try:
        payload = load_tensors(path, "encoder file")
    except RunFolderError as exc:
        raise EncoderFileError(str(exc)) from exc
    if not isinstance(payload, dict) or payload.get("format") != ENCODER_FORMAT:
        raise EncoderFileError(f"{path}: not a SmartPretrain encoder file (made by `sp-train export-encoder`)")
    return payload


def load_encoder(backbone: Backbone, path: Path | str) -> LoadReport:
    """Initialise `backbone`'s encoder from `path`; a tensor whose shape differs is an error naming it."""
    payload = read_encoder(path)
    weights: dict[str, torch.Tensor] = payload["state_dict"]
    own = backbone.state_dict()
    try:
        missing, unexpected = backbone.load_encoder_state_dict(weights)
    except ValueError as exc:
        raise EncoderFileError(f"{path} (model {payload['model']!r}, H={payload['history_steps']}) does not fit this "
                             f"backbone: {exc}") from exc
    return LoadReport(loaded=sorted(k for k in weights if k in own), missing=missing, unexpected=unexpected)
