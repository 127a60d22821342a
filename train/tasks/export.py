"""Pre-trained encoder weights out of a pre-training run (its objective says which: train/runtime/objective_plugin.py
`export`), into the encoder file (encoder_file.py) that fine-tuning starts from."""

from __future__ import annotations

from pathlib import Path

from smartpretrain.train.runtime.objective_plugin import EncoderExport
from smartpretrain.train.runtime.run_folder import RunFolder, load_checkpoint, run_folder_of
from smartpretrain.train.tasks.configs import PretrainConfig
from smartpretrain.train.tasks.encoder_file import (  # noqa: F401 (the file's API, re-exported where it always was)
    ENCODER_FORMAT,
    LoadReport,
    load_encoder,
    read_encoder,
    write_encoder,
)


def exported(run: Path | str, branch: str = "auto") -> tuple[dict, EncoderExport]:
    """(the encoder file's payload, what the objective exported) from a run folder (its last checkpoint) or a
    checkpoint file of a pre-training run."""
    run_dir = run_folder_of(run)
    config = PretrainConfig.from_run(run_dir)
    state = load_checkpoint(run)
    step = int(state["step"])
    total_steps = int(RunFolder(run_dir).read_config().get("total_steps", step))
    backbone = config.backbone()
    model = config.trained_module(backbone)
    model.load_state_dict(state["model"])
    export = config.plugin().export(model, config.objective_settings(), branch, step, max(1, total_steps))
    payload = {
        "format": ENCODER_FORMAT, "model": config.model, "history_steps": backbone.history_steps,
        "model_options": dict(config.model_options), "branch": export.branch, "step": step,
        "ema_init_weight": export.ema_init_weight, "objective": config.objective,
        "run": str(RunFolder(run_dir).path), "state_dict": export.state_dict,
    }
    return payload, export


def encoder_payload(run: Path | str, branch: str = "auto") -> dict:
    """What `export_encoder` writes, in memory (the probes read it without a file)."""
    return exported(run, branch)[0]


def export_encoder(run: Path | str, out: Path | str, branch: str = "auto") -> Path:
    """Write `out` from a run folder (its last checkpoint) or a checkpoint file of a pre-training run."""
    return write_encoder(encoder_payload(run, branch), out)
