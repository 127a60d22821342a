"""Predictions of every CPU preset on the same scene, for the docs' figures page.

Each backbone preset small enough for a CPU (`hivt64`, `qcnet32`, `forecast_mae32`, `hpnet32` by default) is
trained from scratch through `sp-train finetune` with the same short budget on the same generated AV2 scenarios
(`--tracks all`), scored with `sp-train eval` on held-out generated AV2 val scenarios next to constant velocity,
and drawn with `sp-train predict --png-dir` on one val scene: the one whose focal agent travels farthest in its
future, so a wrong prediction shows. The PNGs are shrunk to a palette image (tens of KB) into `--img-dir`;
`--json` / `--md` record the minFDE of each model and of constant velocity, the seconds and the load average.

    .venv/bin/python bench/prediction_gallery.py                       # ~30 min on 2 loaded cores (QCNet, HPNet)
    .venv/bin/python bench/prediction_gallery.py --models forecast_mae32 --steps 10 --ft 16 --val 8   # a smoke run
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _common import REPO, bench_parser, loadavg, machine

BIN = Path(sys.executable).parent
SP_CONVERT, SP_TRAIN = str(BIN / "sp-convert"), str(BIN / "sp-train")
CPU_PRESETS = ("forecast_mae32", "qcnet32", "hpnet32", "hivt64")  # the fast ones first
# HiVT at the benchmark's setting (bench/pretrain_effect.py): 5 m lane vectors, half the step time of 1 m ones
MODEL_OPTIONS = {"hivt64": ["lane_spacing_m=5"]}
TRAIN_SEED, VAL_SEED = 0, 1000  # the pretrain_effect.py seeds: disjoint scenes


def sh(*args: str) -> str:
    """Run one CLI step; its output only when it fails."""
    done = subprocess.run(list(args), capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return done.stdout


def make_data(work: Path, ft: int, val: int) -> tuple[str, str]:
    """Generated AV2 train and val scenarios converted with every track kept (fine-tuning and scoring sets)."""
    native, shards = work / "native", work / "shards"
    if not (shards / "argoverse2" / "val" / "manifest.json").is_file():
        shutil.rmtree(work / "native", ignore_errors=True)
        shutil.rmtree(shards, ignore_errors=True)
        sh(SP_CONVERT, "sample", "argoverse2", "--out", str(native), "--scenarios", str(ft), "--seed", str(TRAIN_SEED),
           "-q")
        sh(SP_CONVERT, "sample", "argoverse2", "--out", str(native), "--scenarios", str(val), "--seed", str(VAL_SEED),
           "--split", "val", "-q")
        sh(SP_CONVERT, "argoverse2", str(native), "--out", str(shards), "--tracks", "all", "--shard-size", "64",
           "--workers", "2", "-q")
    return str(shards / "argoverse2" / "train"), str(shards / "argoverse2" / "val")


def farthest_focal_scene(val: str) -> str:
    """The val scenario whose focal track moves farthest between the current step and its last valid step."""
    from smartpretrain.schema.shardset import ShardSet

    best, best_id = -1.0, ""
    for shard_set in ShardSet.resolve(val):
        for sample in shard_set.iter_samples():
            sc = sample.scenario
            focal = np.flatnonzero(sc.is_focal)
            if focal.size == 0:
                continue
            row, c = int(focal[0]), sc.current_step
            steps = np.flatnonzero(sc.valid[row, c:]) + c
            if steps.size < 2:
                continue
            travelled = float(np.linalg.norm(sc.position[row, steps[-1], :2] - sc.position[row, c, :2]))
            if travelled > best:
                best, best_id = travelled, sc.scenario_id
    if not best_id:
        raise RuntimeError(f"no val scenario of {val} has a moving focal track")
    return best_id


def shrink(png: Path, dest: Path, width: int) -> int:
    """A palette PNG `width` pixels wide: the same picture at a tenth of the bytes."""
    from PIL import Image

    with Image.open(png) as image:
        image = image.convert("RGB")
        height = round(image.height * width / image.width)
        small = image.resize((width, height), Image.LANCZOS).quantize(colors=96, method=Image.Quantize.MEDIANCUT)
        small.save(dest, optimize=True)
    return dest.stat().st_size


def run_model(model: str, args, train: str, val: str, scene: str, work: Path) -> dict:
    run = work / "runs" / model
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.time()
    options = [arg for option in MODEL_OPTIONS.get(model, []) for arg in ("--model-option", option)]
    sh(SP_TRAIN, "finetune", "--model", model, *options, "--shards", train, "--max-steps", str(args.steps),
       "--batch-size", str(args.batch), "--lr", str(args.lr), "--seed", str(args.seed), "--workers", "1", "--log-every",
       str(max(1, args.steps // 10)), "--device", "cpu", "--no-progress", "--no-tensorboard", "--out", str(run))
    seconds = round(time.time() - t0, 1)
    sh(SP_TRAIN, "eval", str(run), "--shards", val, "--out", str(run / "eval.json"), "--no-progress",
       "--no-tensorboard")
    results = json.loads((run / "eval.json").read_text())
    sh(SP_TRAIN, "predict", str(run), "--shards", val, "--scenario", scene, "--png-dir", str(run / "png"),
       "--out", str(run / "predictions.parquet"))
    (png,) = sorted((run / "png").glob("*.png"))
    dest = Path(args.img_dir) / f"prediction-{model}.png"
    size = shrink(png, dest, args.width)
    return {"model": model, "model_options": MODEL_OPTIONS.get(model, []), "finetune_seconds": seconds,
            "eval": results, "png": dest.name,
            "png_bytes": size}


def min_fde(results: dict) -> float | None:
    """The K = 6 minFDE of an eval.json, wherever the set's entry puts it."""
    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key in ("minFDE@6", "minFDE_6", "min_fde@6") and isinstance(value, (int, float)):
                    return float(value)
                found = walk(value)
                if found is not None:
                    return found
        elif isinstance(node, list):
            for value in node:
                found = walk(value)
                if found is not None:
                    return found
        return None
    return walk(results)


def markdown(report: dict) -> str:
    lines = [f"# Prediction gallery ({report['machine']['date']})", "",
             f"Fine-tuned from scratch: {report['steps']} steps of {report['batch']} generated AV2 scenarios "
             f"(lr {report['lr']}, seed {report['seed']}, `--tracks all`), scored on {report['val']} held-out "
             f"generated AV2 val scenarios (focal track, K = 6); drawn on scene `{report['scene']}`. Load average "
             f"{report['machine']['loadavg_at_start']} at start, {report['loadavg_at_end']} at the end.", "",
             "| model | minFDE@6 (m) | vs constant velocity | fine-tune s | picture |", "|---|---:|---:|---:|---|"]
    cv = report["constant_velocity"]["minFDE@6"] if report.get("constant_velocity") else None
    for row in report["models"]:
        fde = row["minFDE@6"]
        ratio = f"{(fde / cv - 1) * 100:+.0f}%" if fde is not None and cv else ""
        lines.append(f"| `{row['model']}` | {fde:.2f} | {ratio} | {row['finetune_seconds']} | `{row['png']}` |")
    if cv:
        lines.append(f"| constant velocity | {cv:.2f} | | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--models", nargs="+", default=list(CPU_PRESETS), help="backbone presets (sp-train models)")
    parser.add_argument("--steps", type=int, default=120, help="fine-tuning steps per model")
    parser.add_argument("--batch", type=int, default=8, help="scenarios per fine-tuning step")
    parser.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (pretrain_effect.py's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of every fine-tune")
    parser.add_argument("--ft", type=int, default=160, help="generated AV2 training scenarios")
    parser.add_argument("--val", type=int, default=32, help="generated AV2 val scenarios (scored; one is drawn)")
    parser.add_argument("--width", type=int, default=560, help="width of the committed PNGs in pixels")
    parser.add_argument("--work", default=str(REPO / "bench" / "out" / "prediction-gallery"), help="scratch folder")
    parser.add_argument("--img-dir", default=str(REPO / "docs" / "img"), help="where the PNGs go")
    parser.add_argument("--json", default=str(REPO / "bench" / "results" / "prediction_gallery.json"))
    parser.add_argument("--md", default=str(REPO / "bench" / "results" / "prediction_gallery.md"))
    args = parser.parse_args(argv)

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    Path(args.img_dir).mkdir(parents=True, exist_ok=True)
    meta = machine()
    train, val = make_data(work, args.ft, args.val)
    scene = farthest_focal_scene(val)
    print(f"scene {scene}; load {loadavg()}", flush=True)
    from pretrain_effect import constant_velocity

    report = {"machine": meta, "steps": args.steps, "batch": args.batch, "lr": args.lr, "seed": args.seed,
              "ft": args.ft, "val": args.val, "scene": scene, "constant_velocity": constant_velocity(val),
              "models": []}
    for model in args.models:
        row = run_model(model, args, train, val, scene, work)
        row["minFDE@6"] = min_fde(row["eval"])
        report["models"].append(row)
        print(f"{model}: minFDE@6 {row['minFDE@6']}, {row['finetune_seconds']} s, {row['png_bytes']} bytes; "
              f"load {loadavg()}", flush=True)
        report["loadavg_at_end"] = loadavg()  # written after every model: a cut run keeps what it measured
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        Path(args.md).write_text(markdown(report))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
