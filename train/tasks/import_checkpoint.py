"""`sp-train import-checkpoint`: an official checkpoint of a family → a run folder that `sp-train eval`, `predict` and
`finetune --init` take as they take a fine-tuned run.

The family says how (its `backbones/<family>/official.py` exports `OFFICIAL_CHECKPOINT`, ../backbones/official.py):
the preset and model options (`parity=official`: the official shapes) that build the network, and the name mapping.
Read here: a Lightning checkpoint (a dict whose "state_dict" holds the weights) or a bare state dict, always with
`torch.load(weights_only=True)`: tensors and plain containers only, never pickled objects. Written (atomically: a
temporary folder renamed into place, so a failed import leaves nothing that looks like a run):

    RUN/config.json               a fine-tuning run's config (model, options, horizons) + "imported": where from
    RUN/checkpoints/last.pt       the weights as a fine-tuned run's checkpoint (step 0)
    RUN/encoder.pt                the encoder as `sp-train export-encoder` writes it (`finetune --init RUN`)

Keys: every key of the file must be one of the model's (an unexpected key names a wrong --format or a mapping gap)
and every encoder key must be there; decoder keys may be missing (a pre-trained encoder, e.g. the released
SmartPretrain pre-training checkpoints): the decoder then keeps its seeded initialisation, which the report says
(fine-tune before evaluating). Torch-free at import: the CLI lists the formats in its --help.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import os
import pickle
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch
    from smartpretrain.train.backbones import Backbone
    from smartpretrain.train.backbones.official import OfficialCheckpoint

BACKBONES = "smartpretrain.train.backbones"
OFFICIAL_MODULE = "official"
SHOWN_KEYS = 5  # keys named in one error line


class ImportCheckpointError(ValueError):
    """A checkpoint or --out that cannot be imported as asked; the message names the file and the reason."""


@dataclass
class ImportReport:
    run: str
    format: str
    model: str
    loaded: int  # tensors taken from the checkpoint
    fresh: list[str]  # model keys the checkpoint lacks (decoder only), left at their initialisation


def formats() -> list[str]:
    """Families whose sub-package has an official.py (found on disk: no torch, no import of the families)."""
    spec = importlib.util.find_spec(BACKBONES)
    if spec is None or not spec.submodule_search_locations:
        return []
    found = set()
    for location in spec.submodule_search_locations:
        for folder in Path(location).iterdir():
            if (folder / "__init__.py").is_file() and (folder / f"{OFFICIAL_MODULE}.py").is_file():
                found.add(folder.name)
    return sorted(found)


def official_checkpoint(family: str) -> OfficialCheckpoint:
    """The family's `official` declaration (its FAMILY object, from its official.py)."""
    from smartpretrain.train.backbones.registry import family as family_plugin

    if family not in formats():
        raise ImportCheckpointError(f"--format {family!r}: no such format; one of {', '.join(formats())}")
    declared = family_plugin(family).official
    if declared is None:
        raise ImportCheckpointError(f"the {family} family declares no official checkpoint format")
    return declared


def _names(keys: list[str]) -> str:
    shown = ", ".join(keys[:SHOWN_KEYS])
    return shown + (f" (+{len(keys) - SHOWN_KEYS} more)" if len(keys) > SHOWN_KEYS else "")


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The weights of a Lightning checkpoint ("state_dict") or of a bare state dict, loaded as plain data."""
    import torch

    if not path.is_file():
        raise ImportCheckpointError(f"{path}: no such file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        reason = next((line.strip() for line in str(exc).splitlines() if "GLOBAL" in line or "global" in line),
                      "it holds Python objects")
        raise ImportCheckpointError(
            f"{path}: holds Python objects that a weights-only load refuses ({reason}); save its weights alone "
            f"(torch.save(checkpoint['state_dict'], ...), in an environment you trust with that file) and import "
            f"that") from exc
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile) as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0].split(". ")[0]
        raise ImportCheckpointError(f"{path}: not a readable torch checkpoint: {reason}") from exc
    state = data.get("state_dict", data) if isinstance(data, dict) else data
    if not isinstance(state, dict) or not state:
        raise ImportCheckpointError(f"{path}: neither a Lightning checkpoint (a dict with 'state_dict') nor a state "
                                    f"dict of tensors")
    odd = sorted(str(k) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor))
    if odd:
        raise ImportCheckpointError(f"{path}: {len(odd)} entries of its state dict are not tensors: {_names(odd)}")
    return state


def _mapped(backbone: Backbone, weights: dict[str, torch.Tensor], path: Path, fmt: str) -> list[str]:
    """Check `weights` against `backbone`'s keys and shapes; returns the (decoder) keys left fresh."""
    own = backbone.state_dict()
    unexpected = sorted(set(weights) - set(own))
    if unexpected:
        raise ImportCheckpointError(f"{path}: {len(unexpected)} keys the --format {fmt} model does not have: "
                                    f"{_names(unexpected)}")
    wrong = sorted(f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in weights.items()
                   if v.shape != own[k].shape)
    if wrong:
        raise ImportCheckpointError(f"{path}: {len(wrong)} tensors of another shape (file vs model): {_names(wrong)}")
    missing = sorted(set(own) - set(weights))
    encoder_missing = sorted(set(missing) & set(backbone.encoder_state_dict()))
    if encoder_missing:
        raise ImportCheckpointError(f"{path}: {len(missing)} keys of the model missing, {len(encoder_missing)} of "
                                    f"them the encoder's: {_names(encoder_missing)}")
    return missing


def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ImportCheckpointError(f"{out}: exists and is not an empty folder; give a new --out")


def _config(official: OfficialCheckpoint, model: str, backbone: Backbone, out: Path,
            imported: dict[str, Any]) -> dict[str, Any]:
    from smartpretrain.train.tasks.configs import FinetuneConfig

    config = FinetuneConfig(shards=[], out=str(out), model=model, model_options=dict(official.model_options),
                            history_steps=backbone.history_steps,
                            future_steps=backbone.future_steps).with_recipe()
    return {**dataclasses.asdict(config), "command": FinetuneConfig.command, "imported": imported}


def _encoder_payload(model: str, backbone: Backbone, official: OfficialCheckpoint, out: Path) -> dict[str, Any]:
    from smartpretrain.train.tasks.export import ENCODER_FORMAT

    return {"format": ENCODER_FORMAT, "model": model, "history_steps": backbone.history_steps,
            "model_options": dict(official.model_options), "branch": "imported", "step": 0, "ema_init_weight": 0.0,
            "objective": "imported", "run": str(out), "state_dict": backbone.encoder_state_dict()}


def import_checkpoint(fmt: str, checkpoint: Path | str, out: Path | str, *, model: str | None = None,
                      seed: int = 0) -> ImportReport:
    """Write run folder `out` from `checkpoint` of format `fmt` (module doc); `model`: a preset of the family
    (default the format's); `seed` initialises what the checkpoint lacks."""
    import torch
    from smartpretrain.train.backbones import build
    from smartpretrain.train.backbones.registry import family_of
    from smartpretrain.train.runtime.run_folder import RunFolder
    from smartpretrain.train.tasks.encoder_file import ENCODER_FILE

    path, out = Path(checkpoint), Path(out)
    official = official_checkpoint(fmt)
    model = model or official.preset
    try:
        if family_of(model) != official.family:
            raise ImportCheckpointError(f"--model {model}: a {family_of(model)} preset, not a {official.family} one")
    except KeyError as exc:
        raise ImportCheckpointError(f"--model {model}: {exc.args[0]}") from exc
    _check_out(out)
    weights = official.to_project(read_state_dict(path))
    torch.manual_seed(seed)
    backbone = build(model, **official.model_options)
    fresh = _mapped(backbone, weights, path, fmt)
    backbone.load_state_dict(weights, strict=False)
    backbone.eval()
    imported = {"format": fmt, "checkpoint": str(path.resolve()), "sha256": _sha256(path),
                "description": official.description, "loaded": len(weights), "fresh": fresh}
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.import-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        folder = RunFolder(staging)
        folder.create(_config(official, model, backbone, out, imported))
        folder.save_checkpoint({"model": backbone.state_dict(), "model_name": model, "imported": imported}, step=0)
        torch.save(_encoder_payload(model, backbone, official, out), staging / ENCODER_FILE)
        if out.is_dir():
            out.rmdir()  # empty (checked above): the rename takes its place
        os.rename(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return ImportReport(run=str(out), format=fmt, model=model, loaded=len(weights), fresh=fresh)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
