"""Pre-trained encoder weights out of a run, and into a fresh backbone for fine-tuning.

The file is a plain dict (loads with `weights_only=True`): the model name and options it belongs to, which branch
it came from, and the state dict of the weights `encode` uses. Loading reports missing and unexpected keys (a
decoder is expected to be missing: fine-tuning trains it fresh) and refuses a shape mismatch with the names.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
from smartpretrain.train.backbones import Backbone
from smartpretrain.train.runtime.run_folder import RunFolder, RunFolderError, load_checkpoint
from smartpretrain.train.ssl.momentum import momentum_at

ENCODER_FORMAT = "smartpretrain.encoder"
ENCODER_FILE = "encoder.pt"  # its name inside a folder (`sp-train import-checkpoint`'s run folders)
# `branch="auto"` takes the momentum encoder unless more than this share of it is still its random initialisation.
MAX_INIT_WEIGHT = 0.5


def ema_init_weight(steps: int, total_steps: int, base_momentum: float) -> float:
    """Weight the momentum encoder still puts on its initial (random) value after `steps` EMA updates:
    the product of m(k) for k = 1..steps. After a short run with m0 = 0.996 it is close to 1 (0.91 after 50
    steps of a 50-step run): such an encoder is practically random, while the online one has learned."""
    weight = 1.0
    for k in range(1, steps + 1):
        weight *= momentum_at(k, total_steps, base_momentum)
    return weight


def choose_branch(branch: str, steps: int, total_steps: int, base_momentum: float,
                  objective: str = "smartpretrain") -> tuple[str, float]:
    """("momentum" | "online", EMA init weight); "auto" = momentum (the official default) unless the EMA is still
    mostly its initialisation (short runs: the demo, quick experiments). An MAE run has one branch, "online"
    (EMA weight 0: nothing of it is an average)."""
    if branch not in ("auto", "momentum", "online"):
        raise ValueError(f"branch must be 'auto', 'momentum' or 'online', got {branch!r}")
    if objective == "mae":
        if branch == "momentum":
            raise ValueError("an --objective mae run has no momentum branch; export it with --branch auto or online")
        return "online", 0.0
    weight = ema_init_weight(steps, total_steps, base_momentum)
    if branch == "auto":
        branch = "momentum" if weight <= MAX_INIT_WEIGHT else "online"
    return branch, weight


def encoder_payload(run: Path | str, branch: str = "auto") -> dict:
    """What `export_encoder` writes, in memory: from a run folder (its last checkpoint) or a checkpoint file of a
    pre-training run (the probes read it without a file)."""
    from smartpretrain.train.tasks.pretrain import PretrainConfig

    run = Path(run)
    run_dir = run if run.is_dir() else run.parent.parent
    config = PretrainConfig.from_run(run_dir)
    state = load_checkpoint(run)
    total_steps = int(RunFolder(run_dir).read_config().get("total_steps", state["step"]))
    branch, init_weight = choose_branch(branch, int(state["step"]), max(1, total_steps), config.base_momentum,
                                        config.objective)
    backbone = config.backbone()
    model = config.trained_module(backbone)
    model.load_state_dict(state["model"])
    weights = model.encoder_state_dict() if config.objective == "mae" else model.encoder_state_dict(branch)
    payload = {
        "format": ENCODER_FORMAT, "model": config.model, "history_steps": backbone.history_steps,
        "model_options": dict(config.model_options), "branch": branch, "step": int(state["step"]),
        "ema_init_weight": init_weight, "objective": config.objective,
        "run": str(RunFolder(run_dir).path), "state_dict": weights,
    }
    return payload


def export_encoder(run: Path | str, out: Path | str, branch: str = "auto") -> Path:
    """Write `out` from a run folder (its last checkpoint) or a checkpoint file of a pre-training run."""
    payload = encoder_payload(run, branch)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, out)
    return out


@dataclass
class LoadReport:
    loaded: list[str]
    missing: list[str]  # backbone weights the file does not have (e.g. the decoder: trained fresh)
    unexpected: list[str]  # weights in the file the backbone does not have


def read_encoder(path: Path | str) -> dict:
    """An encoder file, or a folder holding one as ENCODER_FILE (what `sp-train import-checkpoint` writes)."""
    path = Path(path)
    if path.is_dir():
        if not (path / ENCODER_FILE).is_file():
            raise RunFolderError(f"{path}: a folder without {ENCODER_FILE}; give an encoder file from `sp-train "
                                 f"export-encoder` or a folder from `sp-train import-checkpoint`")
        path = path / ENCODER_FILE
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != ENCODER_FORMAT:
        raise ValueError(f"{path} is not a SmartPretrain encoder file (made by `sp-train export-encoder`)")
    return payload


def load_encoder(backbone: Backbone, path: Path | str) -> LoadReport:
    """Initialise `backbone`'s encoder from `path`; a tensor whose shape differs is an error naming it."""
    payload = read_encoder(path)
    weights: dict[str, torch.Tensor] = payload["state_dict"]
    own = backbone.state_dict()
    try:
        missing, unexpected = backbone.load_encoder_state_dict(weights)
    except ValueError as exc:
        raise ValueError(f"{path} (model {payload['model']!r}, H={payload['history_steps']}) does not fit this "
                         f"backbone: {exc}") from exc
    return LoadReport(loaded=sorted(k for k in weights if k in own), missing=missing, unexpected=unexpected)
