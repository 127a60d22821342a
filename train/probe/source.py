"""What `sp-train probe` probes: a pre-training run (folder or checkpoint file), an exported encoder file, or,
given none, a freshly initialised backbone (the baseline every pre-trained encoder should beat)."""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
from smartpretrain.train.backbones import Backbone, build
from smartpretrain.train.tasks.encoder_file import ENCODER_FORMAT
from smartpretrain.train.tasks.export import encoder_payload


def _payload(source: Path, branch: str) -> dict:
    """The encoder of `source` as `export-encoder` would write it."""
    if source.is_file():
        try:
            payload = torch.load(source, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
            raise ValueError(f"{source}: neither a SmartPretrain encoder file nor a checkpoint ({exc})") from exc
        if isinstance(payload, dict) and payload.get("format") == ENCODER_FORMAT:
            return payload
        if not (isinstance(payload, dict) and "model" in payload and "step" in payload):
            raise ValueError(f"{source}: neither a SmartPretrain encoder file nor a pre-training checkpoint")
    elif not source.is_dir():
        raise FileNotFoundError(f"{source}: no such run folder, checkpoint or encoder file")
    return encoder_payload(source, branch)


def probe_backbone(source: Path | None, *, model: str | None = None, model_options: dict | None = None,
                   history_steps: int | None = None, branch: str = "auto", seed: int = 0) -> tuple[Backbone, str]:
    """(backbone with the encoder's weights, a one-line description of what they are). With a `source`, `model` and
    `model_options` may only repeat the source's own (anything else would be ignored: refused, naming both)."""
    if source is None:
        if model is None:
            raise ValueError("give a run, a checkpoint or an encoder file, or --model for a random-init baseline")
        options = dict(model_options or {})
        if history_steps is not None:
            options["history_steps"] = history_steps
        torch.manual_seed(seed)
        return build(model, **options), f"{model}, random initialisation (seed {seed})"
    payload = _payload(Path(source), branch)
    if model is not None and model != payload["model"]:
        raise ValueError(f"--model {model}, but {source} holds a {payload['model']} encoder: --model only names the "
                         f"backbone of the random baseline (no RUN); leave it out, or give --model {payload['model']}")
    stored_options = dict(payload.get("model_options", {}))
    changed = {k: v for k, v in (model_options or {}).items() if stored_options.get(k, object()) != v}
    if changed:
        raise ValueError(f"--model-option {', '.join(f'{k}={v!r}' for k, v in changed.items())}: {source}'s encoder "
                         f"was trained with {stored_options or 'the preset options'}; other options only describe "
                         f"the random baseline (no RUN)")
    options = {**stored_options, "history_steps": payload["history_steps"]}
    backbone = build(payload["model"], **options)
    missing, unexpected = backbone.load_encoder_state_dict(payload["state_dict"])
    encoded = set(backbone.encoder_state_dict())
    absent = sorted(set(missing) & encoded)
    if absent or unexpected:
        raise ValueError(f"{source}: the encoder weights do not fit {payload['model']}: missing {absent[:5]}, "
                         f"unexpected {unexpected[:5]}")
    what = f"{payload.get('objective', 'smartpretrain')} {payload.get('branch', '?')} encoder"
    return backbone, f"{payload['model']}, {what} of step {payload.get('step', '?')} ({source})"
