"""Does pre-training help a model that has actually learned? Probes during pre-training, then fine-tuning at a
budget where the scratch model clearly beats constant velocity, on generated data, on 2 cores.

bench/pretrain_effect.py compares inits after a fine-tune so short that every HiVT-64 model in it is still worse
than constant velocity: it shows a faster start, not a better predictor. Here the budget is chosen first so that
the scratch model beats constant velocity on held-out minFDE by at least 20% (checked and printed, not assumed);
then, at that same budget:

- scratch vs pre-trained on AV2 only, on all three datasets, and transfer (pre-trained on WOMD + AV1 only, fine-tuned
  on AV2), 3 seeds, minFDE paired per seed;
- every pre-training run probes its online encoder (`--probe-every`, the representation probes of train/probe/) at
  0 / 25 / 50 / 100 / 200 steps on held-out AV2 scenarios, and the all-three runs are also fine-tuned from their
  25-, 50- and 100-step checkpoints, so the table can say whether the probe predicts the fine-tune gain.

Budget (`Budget`; measured on this machine, 1 torch thread): Forecast-MAE-32 (`forecast_mae32`) with a 20-step history
(`history_steps=20`, so that AV1's 50-step and WOMD's 91-step scenarios hold two windows: with its native 50 steps only
AV2 gives window pairs, and "all three" and the transfer row would be AV2 or nothing). HiVT-64 was the first
candidate: at 120 fine-tuning steps it is still ~45% worse than constant velocity (pretrain_effect's table) and the
steps it would need do not fit an hour of 12+ runs. Forecast-MAE-32 at 120 steps of 8 scenarios, lr 2e-3 is ~1 min
per fine-tune. Pre-training: 200 steps of 16 window pairs, lr 1e-3, online encoder (the EMA still holds about half
of its initialisation after 200 steps).

Data: bench/pretrain_effect.py's generated sets (the same seeds and sizes, reused when that bench made them): 400
scenarios per dataset for pre-training (`--tracks complete`), 160 labeled AV2 train scenarios, 320 AV2 val
scenarios; the probes read the first 128 of the val set, the scores read all 320 (focal track, and multi-agent).

Usage: nice -n 10 .venv/bin/python bench/probe_effect.py [--seeds 0 1 2] [--quick]
Runs are cached under OUT/work-<hash of the budget>/runs/<variant>/seed<k>/result.json (an interrupted run resumes).
Writes OUT/results.json, OUT/results.md and OUT/probe_curves.png.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pretrain_effect as effect
import torch
from _common import bench_parser

REPO = Path(__file__).resolve().parent.parent
ALL3 = ("argoverse2", "argoverse1", "waymo")


@dataclasses.dataclass(frozen=True)
class Budget:
    """Model and budgets of one mode; its hash names the run cache."""

    model: str = "forecast_mae32"
    model_options: tuple[tuple[str, Any], ...] = (("history_steps", 20),)
    pretrain_steps: int = 200
    probe_every: int = 25
    finetune_from: tuple[int, ...] = (25, 50, 100)  # extra fine-tunes of the all-three runs from these steps
    pretrain_batch: int = 16
    pretrain_lr: float = 1e-3
    finetune_steps: int = 120
    finetune_batch: int = 8
    finetune_lr: float = 2e-3
    probe_scenarios: int = 128
    probe_batch: int = 32

    def key(self) -> str:
        return hashlib.sha256(json.dumps(dataclasses.asdict(self), sort_keys=True).encode()).hexdigest()[:10]

    @property
    def options(self) -> dict[str, Any]:
        return dict(self.model_options)


QUICK = Budget(pretrain_steps=8, probe_every=4, finetune_from=(4,), finetune_steps=6, probe_scenarios=16,
               probe_batch=8)


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    sources: tuple[str, ...] = ()

    @property
    def slug(self) -> str:
        return effect.slug(self.name)


VARIANTS = (Variant("scratch"), Variant("pt AV2 only", ("argoverse2",)), Variant("pt all three", ALL3),
            Variant("pt WOMD + AV1 (transfer)", ("waymo", "argoverse1")))
TABLE_STEPS = (0, 25, 50, 100, 200)  # the probe table's rows (every probed step is in results.json and the PNG)
PROBED = ("retrieval_top1", "retrieval_top5", "retrieval_chance_top1", "probe_ade", "cv_ade",
          "probe_cv_error_removed", "effective_rank", "mean_pairwise_cos")


def probe_rows(metrics_csv: Path) -> dict[int, dict[str, float]]:
    """The probe rows of a pre-training run's metrics.csv, by step."""
    out: dict[int, dict[str, float]] = {}
    for row in effect.csv_rows(metrics_csv):
        if row.get("probe/retrieval_top1"):
            out[int(row["step"])] = {k: float(row[f"probe/{k}"]) for k in PROBED if row.get(f"probe/{k}")}
    return out


def finetune_and_score(folder: Path, encoder: str | None, seed: int, budget: Budget, data: dict[str, Any]
                       ) -> dict[str, Any]:
    from smartpretrain.train.tasks.evaluate import evaluate
    from smartpretrain.train.tasks.finetune import FinetuneConfig, finetune

    t0 = time.time()
    config = FinetuneConfig(shards=[data["finetune"]], out=str(folder), model=budget.model, init=encoder,
                            max_steps=budget.finetune_steps, batch_size=budget.finetune_batch, lr=budget.finetune_lr,
                            warmup_steps=0, seed=seed, workers=0, log_every=5, checkpoint_every=10**9,
                            model_options=budget.options)
    summary = finetune(config, progress=False)
    rows = effect.csv_rows(folder / "metrics.csv")
    focal = evaluate(folder, [data["val"]], progress=False)[data["val"]]
    multi = evaluate(folder, [data["val"]], progress=False, scored="multi-agent")[data["val"]]
    shutil.rmtree(folder / "checkpoints", ignore_errors=True)
    return {"val": focal, "val_multi_agent": multi, "steps": summary.get("steps"),
            "loss_last": float(rows[-1]["loss"]), "seconds": round(time.time() - t0, 1)}


def run_variant(variant: Variant, seed: int, budget: Budget, data: dict[str, Any], root: Path) -> dict[str, Any]:
    """Pre-train with probes (if any), fine-tune from the last step (and, for all three, from earlier ones)."""
    from smartpretrain.train.tasks.export import export_encoder
    from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain

    folder = root / variant.slug / f"seed{seed}"
    result_file = folder / "result.json"
    if result_file.is_file():
        return json.loads(result_file.read_text())
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    t0 = time.time()
    result: dict[str, Any] = {"variant": variant.name, "seed": seed}
    if not variant.sources:
        # scratch is step 0 of every curve: a randomly initialised encoder
        result["finetune"] = {0: finetune_and_score(folder / "finetune", None, seed, budget, data)}
    else:
        shards = [data["pretrain"]["complete"][s] for s in variant.sources]
        extra = budget.finetune_from if variant.sources == ALL3 else ()
        config = PretrainConfig(
            shards=shards, out=str(folder / "pretrain"), model=budget.model, max_steps=budget.pretrain_steps,
            batch_size=budget.pretrain_batch, lr=budget.pretrain_lr, warmup_steps=max(1, budget.pretrain_steps // 20),
            seed=seed, workers=0, log_every=5, checkpoint_every=min(extra) if extra else 10**9,
            model_options=budget.options, probe_every=budget.probe_every, probe_shards=[data["val"]],
            probe_scenarios=budget.probe_scenarios, probe_batch_size=budget.probe_batch)
        summary = pretrain(config, progress=False)
        result["pretrain"] = {"steps": summary["steps"], "seconds": round(time.time() - t0, 1),
                              "losses": effect.loss_trend(folder / "pretrain" / "metrics.csv"),
                              "probes": probe_rows(folder / "pretrain" / "metrics.csv")}
        result["finetune"] = {}
        for step in (*extra, budget.pretrain_steps):
            checkpoint = folder / "pretrain" / "checkpoints" / f"step-{step:06d}.pt"
            source = checkpoint if step != budget.pretrain_steps else folder / "pretrain"
            encoder = str(export_encoder(source, folder / f"encoder-{step}.pt", "online"))
            result["finetune"][step] = finetune_and_score(folder / f"finetune-{step}", encoder, seed, budget, data)
        shutil.rmtree(folder / "pretrain" / "checkpoints", ignore_errors=True)
    result["seconds"] = round(time.time() - t0, 1)
    result_file.write_text(json.dumps(result, indent=2))
    return json.loads(result_file.read_text())  # JSON keys as they come back from the cache (steps as strings)


# --- report ------------------------------------------------------------------------------------------------------


def spread(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else float("nan"))


def pct(pair: tuple[float, float]) -> str:
    mean, std = pair
    return f"{mean * 100:+.1f} ± {std * 100:.1f}%" if std == std else f"{mean * 100:+.1f}%"


def summarise(results: list[dict[str, Any]], budget: Budget, cv: dict[str, float],
              cv_multi: dict[str, float]) -> dict[str, Any]:
    by: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by.setdefault(r["variant"], []).append(r)
    last = str(budget.pretrain_steps)
    scratch = {r["seed"]: r["finetune"]["0"] for r in by.get("scratch", [])}
    rows: dict[str, Any] = {}
    for variant in VARIANTS:
        runs = sorted(by.get(variant.name, []), key=lambda r: r["seed"])
        if not runs:
            continue
        at = "0" if not variant.sources else last
        scores = [r["finetune"][at] for r in runs]
        row: dict[str, Any] = {"seeds": [r["seed"] for r in runs]}
        for m in effect.METRICS:
            row[m] = spread([s["val"][m] for s in scores])
        row["multi_agent_minFDE@6"] = spread([s["val_multi_agent"]["minFDE@6"] for s in scores])
        row["vs_cv"] = row["minFDE@6"][0] / cv["minFDE@6"] - 1.0
        paired = [s["val"]["minFDE@6"] / scratch[r["seed"]]["val"]["minFDE@6"] - 1.0
                  for r, s in zip(runs, scores) if r["seed"] in scratch]
        paired_multi = [s["val_multi_agent"]["minFDE@6"] / scratch[r["seed"]]["val_multi_agent"]["minFDE@6"] - 1.0
                        for r, s in zip(runs, scores) if r["seed"] in scratch]
        row["paired"] = spread(paired) if paired else (float("nan"), float("nan"))
        row["paired_multi"] = spread(paired_multi) if paired_multi else (float("nan"), float("nan"))
        if variant.sources:
            steps = sorted({int(s) for r in runs for s in r["pretrain"]["probes"]})
            row["probes"] = {step: {k: spread([r["pretrain"]["probes"][str(step)][k] for r in runs])
                                    for k in PROBED} for step in steps}
            for key, scored in (("finetune_by_step", "val"), ("finetune_by_step_multi", "val_multi_agent")):
                row[key] = {}
                for step in sorted({int(s) for r in runs for s in r["finetune"]}):
                    gains = [r["finetune"][str(step)][scored]["minFDE@6"] / scratch[r["seed"]][scored]["minFDE@6"]
                             - 1.0 for r in runs if str(step) in r["finetune"] and r["seed"] in scratch]
                    row[key][step] = spread(gains) if gains else (float("nan"), float("nan"))
        rows[variant.name] = row
    return {"variants": rows, "constant_velocity": cv, "constant_velocity_multi_agent": cv_multi}


def probe_gain_correlation(summary: dict[str, Any], key: str = "finetune_by_step") -> dict[str, float]:
    """Across every (variant, pre-training step) with a fine-tune: Pearson r between each probe (seed means) and
    the paired minFDE change (`key`: on the focal tracks, or `finetune_by_step_multi` on the multi-agent set);
    step 0 (random init, scratch's change 0) included."""
    points: list[tuple[dict[str, float], float]] = []
    for row in summary["variants"].values():
        for step, gain in row.get(key, {}).items():
            if step in row["probes"]:
                points.append(({k: v[0] for k, v in row["probes"][step].items()}, gain[0]))
    first = next((row for row in summary["variants"].values() if "probes" in row), None)
    if first is not None and 0 in first["probes"]:
        points.append(({k: v[0] for k, v in first["probes"][0].items()}, 0.0))
    out: dict[str, float] = {"points": float(len(points))}
    if len(points) >= 3:
        gains = np.array([g for _, g in points])
        for k in ("retrieval_top1", "probe_cv_error_removed", "effective_rank"):
            xs = np.array([p[k] for p, _ in points])
            out[k] = float(np.corrcoef(xs, gains)[0, 1]) if xs.std() > 0 and gains.std() > 0 else float("nan")
    return out


def markdown(summary: dict[str, Any], correlation: dict[str, dict[str, float]], meta: dict[str, Any]) -> str:
    cv, cv_multi = summary["constant_velocity"], summary["constant_velocity_multi_agent"]
    lines = [f"# Pre-training at a budget where the model has learned ({meta['budget']['model']}, generated data, "
             f"{meta['mode']} mode)", "", f"Budget: {json.dumps(meta['budget'])}; seeds {meta['seeds']}.", "",
             "Fine-tuned from the online encoder of the last pre-training step; scored on the AV2 val set's focal "
             "tracks (and the multi-agent set); minFDE changes paired per seed with that seed's scratch run.", "",
             "| variant | seeds | minADE@6 | minFDE@6 | MR@6 | minFDE vs constant velocity | paired vs scratch | "
             "multi-agent minFDE@6 | paired vs scratch |", "|---|---|---|---|---|---|---|---|---|"]
    for name, row in summary["variants"].items():
        lines.append(f"| {name} | {len(row['seeds'])} | {effect.fmt(row['minADE@6'])} | {effect.fmt(row['minFDE@6'])} "
                     f"| {effect.fmt(row['MR@6'])} | {row['vs_cv'] * 100:+.1f}% | {pct(row['paired'])} | "
                     f"{effect.fmt(row['multi_agent_minFDE@6'])} | {pct(row['paired_multi'])} |")
    lines.append(f"| constant velocity (no learning) | - | {cv['minADE@6']:.3f} | {cv['minFDE@6']:.3f} | "
                 f"{cv['MR@6']:.3f} | | | {cv_multi['minFDE@6']:.3f} | |")
    lines += ["", "Probes of the online encoder during pre-training (mean over seeds; held-out AV2 val scenarios) and "
              "the fine-tune minFDE change vs scratch from that step's encoder, where one was fine-tuned:", "",
              "| variant | step | retrieval top-1 (chance) | top-5 | linear probe ADE (CV) | CV error removed | "
              "effective rank | mean cos | fine-tuned minFDE vs scratch | multi-agent |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name, row in summary["variants"].items():
        for step, p in row.get("probes", {}).items():
            if step not in TABLE_STEPS and step not in row["finetune_by_step"]:
                continue  # every probed step is in results.json and the PNG
            gain, multi = row["finetune_by_step"].get(step), row["finetune_by_step_multi"].get(step)
            lines.append(f"| {name} | {step} | {p['retrieval_top1'][0]:.3f} ({p['retrieval_chance_top1'][0]:.4f}) | "
                         f"{p['retrieval_top5'][0]:.3f} | {p['probe_ade'][0]:.3f} ({p['cv_ade'][0]:.3f}) | "
                         f"{p['probe_cv_error_removed'][0] * 100:+.1f}% | {p['effective_rank'][0]:.1f} | "
                         f"{p['mean_pairwise_cos'][0]:.3f} | {pct(gain) if gain else ''} | "
                         f"{pct(multi) if multi else ''} |")
    for label, values in correlation.items():
        if values.get("points", 0) >= 3:
            lines += ["", f"Pearson r between each probe and the fine-tune minFDE change ({label}) over "
                      f"{values['points']:.0f} (variant, step) points, step 0 = scratch (negative r: a higher probe "
                      "goes with a lower minFDE): "
                      + ", ".join(f"{k} {v:+.2f}" for k, v in values.items() if k != "points") + "."]
    lines += ["", f"Wall time: {meta['wall_s']:.0f} s ({meta['machine']})."]
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("retrieval_top1", "cross-window retrieval top-1"),
              ("probe_cv_error_removed", "linear probe: CV error removed"),
              ("effective_rank", "effective rank"),
              ("finetune_by_step_multi", "fine-tuned minFDE vs scratch, multi-agent"),
              ("finetune_by_step", "fine-tuned minFDE vs scratch, focal"))
    percent = ("probe_cv_error_removed", "finetune_by_step_multi", "finetune_by_step")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8))
    for ax, (key, title) in zip(axes, panels):
        for name, row in summary["variants"].items():
            if "probes" not in row:
                continue
            if key.startswith("finetune"):
                steps = sorted(row[key])
                values = [row[key][s] for s in steps]
                steps, values = [0, *steps], [(0.0, 0.0), *values]  # step 0: scratch itself
            else:
                steps = sorted(row["probes"])
                values = [row["probes"][s][key] for s in steps]
            scale = 100 if key in percent else 1
            mean = np.array([v[0] for v in values]) * scale
            std = np.nan_to_num(np.array([v[1] for v in values])) * scale
            ax.errorbar(steps, mean, yerr=std, marker="o", capsize=3, label=name)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("pre-training steps")
        if key in percent:
            ax.set_ylabel("%")
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--quick", action="store_true", help="tiny budgets (smoke test; numbers meaningless)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=None, help="output folder (default bench/out/probe_effect)")
    parser.add_argument("--only", nargs="+", default=None, help="run only these variants (slugs, e.g. scratch)")
    args = parser.parse_args(argv)
    budget = QUICK if args.quick else Budget()
    sizes = effect.QUICK if args.quick else effect.FULL
    out = args.out or REPO / "bench" / "out" / ("probe_effect-quick" if args.quick else "probe_effect")
    t0 = time.time()
    # pretrain_effect's data (same seeds and sizes; made there or here)
    data_root = REPO / "bench" / "out" / ("pretrain_effect-quick" if args.quick else "pretrain_effect")
    data = effect.make_data(data_root / f"work-{sizes.key()}-online" / "data", sizes)
    cv = effect.constant_velocity(data["val"])
    cv_multi = effect.constant_velocity(data["val"], "multi-agent")
    print(f"data ready; constant velocity minFDE@6 {cv['minFDE@6']:.3f} (focal), {cv_multi['minFDE@6']:.3f} "
          f"(multi-agent)", flush=True)
    work = out / f"work-{budget.key()}" / "runs"
    todo = [v for v in VARIANTS if not args.only or v.slug in args.only]
    # scratch first on every seed: it decides whether the budget is meaningful at all
    plan = [(s, v) for v in todo[:1] for s in args.seeds] + [(s, v) for s in args.seeds for v in todo[1:]]
    meta: dict[str, Any] = {"mode": "quick" if args.quick else "default", "budget": dataclasses.asdict(budget),
                            "seeds": args.seeds, "machine": f"{torch.get_num_threads()} torch threads, CPU"}
    text = ""
    for seed, variant in plan:
        r = run_variant(variant, seed, budget, data, work)
        final = r["finetune"][max(r["finetune"], key=int)]
        print(f"[{time.time() - t0:6.0f} s] {variant.name:28s} seed {seed}: minFDE@6 {final['val']['minFDE@6']:.3f}"
              f" (constant velocity {cv['minFDE@6']:.3f}; {r['seconds']:.0f} s)", flush=True)
        cached = [json.loads(p.read_text()) for p in sorted(work.glob("*/seed*/result.json"))]
        summary = summarise([c for c in cached if c["seed"] in args.seeds], budget, cv, cv_multi)
        correlation = {"focal tracks": probe_gain_correlation(summary),
                       "multi-agent": probe_gain_correlation(summary, "finetune_by_step_multi")}
        meta["wall_s"] = time.time() - t0
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps({"meta": meta, "correlation": correlation, **summary,
                                                      "runs": cached}, indent=2, default=str))
        text = markdown(summary, correlation, meta)
        (out / "results.md").write_text(text)
        plot(summary, out / "probe_curves.png")
    print("\n" + text)
    scratch = summarise([json.loads(p.read_text()) for p in work.glob("scratch/seed*/result.json")], budget, cv,
                        cv_multi)["variants"].get("scratch")
    if scratch is not None and not args.quick and scratch["vs_cv"] > -0.2:
        print(f"warning: scratch is only {scratch['vs_cv'] * 100:+.1f}% vs constant velocity (the budget should give "
              f"at least -20%)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
