"""The generated pre-training sets the training benches share: each dataset's native generator, then sp-convert.

bench/pretrain_effect.py and bench/mixed_losses.py pre-train on the same kind of data (N scenarios per dataset, one
generator seed, shards of 64): this module writes them once per folder and dataset, so that adding a dataset to a
bench reuses the sets already made (a shard set is finished when its manifest.json exists: sp-convert writes it
last) and an interrupted preparation redoes only the unfinished dataset.

Horizons: each set keeps its converter's default padding (110 steps) except Lyft, whose benchmark cut is 150 steps
(100 observed + 50 predicted) and needs `--horizon 150`. Pre-training reads window pairs of the backbone's history
length, so sets of different T mix in one stream (the batches hold windows, not whole scenarios).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

SP_CONVERT = str(Path(sys.executable).parent / "sp-convert")


@dataclass(frozen=True)
class PretrainSet:
    """How to make one dataset's generated pre-training shards: the generator, the native folder the converter
    reads (relative to the generator's output), the converter's extra options, the shard split it writes."""

    kind: str
    source: str
    options: tuple[str, ...]
    split: str

    def convert_args(self, native: Path) -> list[str]:
        return [self.kind, str(native / self.source), *(o.format(native=native) for o in self.options)]


PRETRAIN_SETS = {
    "argoverse2": PretrainSet("argoverse2", "train", ("--workers", "2"), "train"),
    "argoverse1": PretrainSet("argoverse1", "train", ("--map-dir", "{native}/maps"), "train"),
    "waymo": PretrainSet("waymo", "training", (), "training"),
    "lyft": PretrainSet("lyft", "scenes/train.zarr",
                        ("--map", "{native}/semantic_map/semantic_map.pb", "--horizon", "150"), "train"),
    "interaction": PretrainSet("interaction", "", (), "recorded"),
}
ALL_THREE = ("argoverse2", "argoverse1", "waymo")
ALL_FIVE = (*ALL_THREE, "lyft", "interaction")


def sh(*args: str) -> None:
    """Run a CLI step quietly; show its output only when it fails (the converter's bars would flood the log)."""
    done = subprocess.run(list(args), capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-2000:]}")


def native_sample(root: Path, dataset: str, scenarios: int, seed: int) -> Path:
    """The generator's native files for `dataset` under root/native/<name> (a `.done` file marks them whole)."""
    spec = PRETRAIN_SETS[dataset]
    name = {"argoverse2": "pt-av2", "argoverse1": "pt-av1", "waymo": "pt-womd"}.get(dataset, f"pt-{dataset}")
    native = root / "native" / name
    marker = native / ".done"
    if not marker.is_file():
        shutil.rmtree(native, ignore_errors=True)
        sh(SP_CONVERT, "sample", spec.kind, "--out", str(native), "--scenarios", str(scenarios), "--seed", str(seed),
           "-q")
        marker.write_text(json.dumps({"scenarios": scenarios, "seed": seed}))
    return native


def pretrain_shards(root: Path, datasets: tuple[str, ...], tracks: tuple[str, ...], scenarios: int, seed: int,
                    shard_size: int = 64) -> dict[str, dict[str, str]]:
    """{tracks: {dataset: shard folder}} under root/shards-<tracks>/, making only the sets not finished yet."""
    out: dict[str, dict[str, str]] = {t: {} for t in tracks}
    for dataset in datasets:
        spec = PRETRAIN_SETS[dataset]
        for policy in tracks:
            shards = root / f"shards-{policy}"
            folder = shards / spec.kind / spec.split
            if not (folder / "manifest.json").is_file():
                shutil.rmtree(folder, ignore_errors=True)
                native = native_sample(root, dataset, scenarios, seed)
                sh(SP_CONVERT, *spec.convert_args(native), "--out", str(shards), "--tracks", policy,
                   "--shard-size", str(shard_size), "-q")
            out[policy][dataset] = str(folder)
    return out
