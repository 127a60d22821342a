"""Every step's losses of a fixed set of short seeded runs, to show that a refactoring of train/ changed no number.

Not a benchmark and not a test (the values change legitimately when a model or an objective changes): a check to
run before and after a change that must keep the training arithmetic. On tiny generated AV2 shards (made with
`sp-convert sample` + `sp-convert argoverse2` in `--work`), on the CPU with one thread and no loader workers, it
runs through the `sp-train` CLI (in this process, so its option defaults are part of what is checked), for every
registered family's CPU preset (hivt64, qcnet32, forecast_mae32, hpnet32):

  pretrain (SmartPretrain; and `--objective mae` for the families whose backbone exposes tokens, Forecast-MAE)
  → export-encoder → finetune --init from that encoder,

and three runs with objective options away from their defaults (HiVT: the paper variant with other τ, λ, pair
sampling, momentum and reconstruction loss; `--no-tcl`; the MAE with other mask ratios),

a few steps each, every step logged. Recorded per run: the total loss of every optimizer step exactly (the float32
value `backward` was called on, as `float.hex`), every metrics.csv column of every step except the wall-clock ones,
and the sha256 of the final weights (bit-exact: any step that differed in any bit changes them) and of the exported
encoder's weights.

    .venv/bin/python bench/seeded_losses.py --json /work/baseline/losses-before.json
    ... change the code ...
    .venv/bin/python bench/seeded_losses.py --compare /work/baseline/losses-before.json   # exit 1 on a difference
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported: one thread, deterministic reductions
os.environ.setdefault("MKL_NUM_THREADS", "1")

import csv
import hashlib
import json
import shutil
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from _common import bench_parser, loadavg

PRESETS = ("hivt64", "qcnet32", "forecast_mae32", "hpnet32")  # every family's CPU preset
TIMING_COLUMNS = {"step_ms", "data_wait_ms", "scenarios_per_s"}  # wall clock: not part of the arithmetic
SEED = "7"
PRETRAIN_STEPS = "3"
FINETUNE_STEPS = "3"
BATCH = "2"


@dataclass(frozen=True)
class Case:
    model: str
    objective: str  # "smartpretrain" or "mae"
    options: tuple[str, ...] = ()  # further `sp-train pretrain` options
    label: str = ""

    @property
    def name(self) -> str:
        return f"{self.model}-{self.objective}" + (f"-{self.label}" if self.label else "")


def sp_convert(*args: str | Path) -> None:
    command = [sys.executable, "-m", "smartpretrain.convert.cli", *map(str, args)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"failed ({done.returncode}): {' '.join(command)}\n{done.stderr}")


def make_shards(work: Path) -> Path:
    """8 generated AV2 training scenarios (all tracks, so every run has agents to train on), shards of 4."""
    sp_convert("sample", "argoverse2", "--out", work / "native", "--scenarios", "8", "--seed", "5", "--quiet")
    sp_convert("argoverse2", work / "native", "--out", work / "shards", "--tracks", "all", "--shard-size", "4",
               "--quiet")
    return work / "shards" / "argoverse2" / "train"


class LossRecorder:
    """Records the value of every scalar `backward` is called on (the loop's total loss per optimizer step)."""

    def __init__(self) -> None:
        self.values: list[float] = []

    @contextmanager
    def active(self):
        import torch

        original = torch.Tensor.backward

        def backward(tensor, *args, **kwargs):
            if tensor.ndim == 0:
                self.values.append(float(tensor.detach()))
            return original(tensor, *args, **kwargs)

        torch.Tensor.backward = backward
        try:
            yield self
        finally:
            torch.Tensor.backward = original


def weights_digest(state: dict) -> str:
    """sha256 over every tensor of a state dict (names sorted; dtype, shape and bytes)."""
    import torch

    digest = hashlib.sha256()
    for name in sorted(state):
        value = state[name]
        if isinstance(value, torch.Tensor):
            tensor = value.detach().cpu().contiguous().reshape(-1)
            digest.update(f"{name}:{value.dtype}:{tuple(value.shape)}".encode())
            digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def metrics_rows(run: Path) -> list[dict[str, str]]:
    with open(run / "metrics.csv", newline="") as handle:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(handle)]


def invoke(*args: str | Path) -> None:
    from smartpretrain.train.cli import app
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    if result.exit_code:
        raise SystemExit(f"sp-train {' '.join(map(str, args))} failed ({result.exit_code}):\n{result.output}")


def record_run(recorder: LossRecorder, run: Path, *args: str | Path) -> dict:
    import torch

    recorder.values.clear()
    with recorder.active():
        invoke(*args, "--out", run, "--seed", SEED, "--batch-size", BATCH, "--workers", "0", "--device", "cpu",
               "--log-every", "1", "--no-progress", "--no-tensorboard")
    state = torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    return {"losses": [v.hex() for v in recorder.values], "losses_decimal": [repr(v) for v in recorder.values],
            "metrics": metrics_rows(run), "final_weights_sha256": weights_digest(state["model"])}


def run_case(case: Case, shards: Path, work: Path, recorder: LossRecorder) -> dict:
    import torch

    root = work / "runs" / case.name
    pre = record_run(recorder, root / "pretrain", "pretrain", "--shards", shards, "--model", case.model,
                     "--objective", case.objective, "--max-steps", PRETRAIN_STEPS, *case.options)
    encoder = root / "encoder.pt"
    invoke("export-encoder", root / "pretrain", "--out", encoder)
    payload = torch.load(encoder, map_location="cpu", weights_only=True)
    fine = record_run(recorder, root / "finetune", "finetune", "--shards", shards, "--init", encoder,
                      "--max-steps", FINETUNE_STEPS)
    return {"pretrain": pre, "encoder": {"branch": payload["branch"], "step": payload["step"],
                                         "weights_sha256": weights_digest(payload["state_dict"])},
            "finetune": fine}


def cases() -> list[Case]:
    from smartpretrain.train.backbones import build
    from smartpretrain.train.backbones.base import MaskedTokenBackbone

    out = []
    for model in PRESETS:
        out.append(Case(model, "smartpretrain"))
        if isinstance(build(model), MaskedTokenBackbone):
            out.append(Case(model, "mae"))
    # objective options away from their defaults reach the objective (flags → config → objective)
    out.append(Case("hivt64", "smartpretrain", ("--ssl-variant", "paper", "--tau", "0.1", "--lam", "0.5",
                                                "--unordered", "--pair-sampling", "anchor-first",
                                                "--base-momentum", "0.99", "--recon-loss", "smooth_l1"), "options"))
    out.append(Case("hivt64", "smartpretrain", ("--no-tcl",), "no-tcl"))
    out.append(Case("forecast_mae32", "mae", ("--mae-agent-mask-ratio", "0.3", "--mae-lane-mask-ratio", "0.7"),
                    "ratios"))
    return out


def differences(before: dict, after: dict, where: str = "") -> list[str]:
    """Every leaf that differs, named by its path; a loss is shown with its decimal value and the ulp distance."""
    if isinstance(before, dict) and isinstance(after, dict):
        out = [f"{where}/{k}: missing now" for k in sorted(before.keys() - after.keys())]
        out += [f"{where}/{k}: new" for k in sorted(after.keys() - before.keys())]
        for k in sorted(before.keys() & after.keys()):
            out += differences(before[k], after[k], f"{where}/{k}")
        return out
    if isinstance(before, list) and isinstance(after, list):
        if len(before) != len(after):
            return [f"{where}: {len(before)} entries before, {len(after)} now"]
        pairs = enumerate(zip(before, after, strict=True))
        return [d for i, (b, a) in pairs for d in differences(b, a, f"{where}[{i}]")]
    if before != after:
        if isinstance(before, str) and before.startswith(("0x", "-0x")) and "p" in before:
            import numpy as np

            b, a = np.float32(float.fromhex(before)), np.float32(float.fromhex(after))
            ulps = abs(int(b.view(np.int32)) - int(a.view(np.int32)))
            return [f"{where}: {float(b)!r} before, {float(a)!r} now ({ulps} float32 ulp)"]
        return [f"{where}: {before!r} before, {after!r} now"]
    return []


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--work", type=Path, default=Path("/tmp/seeded-losses"),
                        help="folder for the shards and runs (wiped first)")
    parser.add_argument("--json", type=Path, default=None, help="write the recorded losses here")
    parser.add_argument("--compare", type=Path, default=None, help="losses of an earlier run to compare with")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    if args.work.exists():
        shutil.rmtree(args.work)
    args.work.mkdir(parents=True)
    shards = make_shards(args.work)
    recorder = LossRecorder()
    found = {}
    for case in cases():
        found[case.name] = run_case(case, shards, args.work, recorder)
        for phase in ("pretrain", "finetune"):
            values = ", ".join(f"{float.fromhex(v):.9g}" for v in found[case.name][phase]["losses"])
            print(f"{case.name:28s} {phase:8s} losses {values}")
    print(f"load average {loadavg()}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(found, indent=1, sort_keys=True) + "\n")
    if args.compare:
        problems = differences(json.loads(args.compare.read_text()), found)
        for line in problems:
            print(line)
        steps = sum(len(c[p]["losses"]) for c in found.values() for p in ("pretrain", "finetune"))
        print(f"compared {len(found)} cases ({steps} optimizer steps) with {args.compare}: "
              + (f"{len(problems)} differences" if problems else "every loss, metric and weight identical"))
        return 1 if problems else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
