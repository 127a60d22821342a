"""Why does the three-dataset mix's TRL rise while AV2 alone falls? Per-source losses of seeded pre-trainings.

bench/results/pretrain_effect-qcnet32.md: pre-training qcnet32 (paper SSL variant, 50 steps) on AV2 + AV1 + WOMD
shows TRL going 4.27 -> 6.83 (mean of the first / last quarter of the logged steps) while AV2 alone goes
8.27 -> 5.56. This script reruns those two pre-trainings with the same data and budget (400 generated scenarios
per dataset, `--tracks complete`, shards of 64; 50 steps of 16 scenarios, lr 1e-3, warm-up 2 steps, seed 0),
logging every step, so that metrics.csv holds the per-source losses (`trl/<dataset>`, `tcl/<dataset>`,
`count/<dataset>`: train/runtime/per_source.py), and it measures each dataset's reconstruction targets as TRL
sees them (qcnet32's window pairs, in the backbone's frame): gap t' - t, distance of the target from the
agent's anchor pose, speed, and the L1 of two predictors without learning (zeros: where TRL starts; constant
velocity). Writes bench/results/mixed_losses.{json,md,png}.

`--datasets five` runs the same on all five generated sets (AV2 + AV1 + WOMD + Lyft + INTERACTION, 400 scenarios
each, as bench/pretrain_effect.py's "pt all five"): one pre-training that logs `tcl/`, `trl/`, `loss/`, `count/`
for every source, beside the AV2-only run; bench/results/mixed_losses-five.{json,md,png}.

Usage: nice -n 10 .venv/bin/python bench/mixed_losses.py [--datasets three|five] [--seeds 0 1] [--steps 50]
       [--out DIR] [--data DIR]
Runs are cached under OUT/runs/<variant>-seed<k>/ (a finished one is not rerun); the generated sets under --data
(bench/_pretrain_sets.py's layout, so bench/pretrain_effect.py's data folder can be reused as it is).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import bench_parser, loadavg
from _pretrain_sets import ALL_FIVE, ALL_THREE, pretrain_shards

REPO = Path(__file__).resolve().parent.parent
MODEL = "qcnet32"
PER_DATASET, SHARD_SIZE, DATA_SEED = 400, 64, 0  # as bench/pretrain_effect.py's FULL sizes
# --datasets: the mixed run's sources, its name, and the report's file stem
MIXES = {"three": ("all three", ALL_THREE, "mixed_losses"), "five": ("all five", ALL_FIVE, "mixed_losses-five")}
COLORS = {"argoverse2": "tab:blue", "argoverse1": "tab:orange", "waymo": "tab:green", "lyft": "tab:red",
          "interaction": "tab:purple"}


def make_data(root: Path, datasets: tuple[str, ...]) -> dict[str, str]:
    """The pre-training sets of bench/pretrain_effect.py (same generator seed, sizes, shard size, track policy)."""
    return pretrain_shards(root, datasets, ("complete",), PER_DATASET, DATA_SEED, SHARD_SIZE)["complete"]


def target_stats(shard_set: str, seed: int) -> dict[str, float]:
    """Each training agent's reconstruction target of epoch 0 (qcnet32's window pairs, the backbone's frame)."""
    from smartpretrain.train.backbones import build
    from smartpretrain.train.data.pair_batch import collate_pair_batch
    from smartpretrain.train.data.pairs import WindowPairs
    from smartpretrain.train.data.stream import ShardStream

    backbone = build(MODEL)
    pairs = [p for p in WindowPairs(ShardStream([shard_set], seed=seed), backbone.history_steps, seed=seed)]
    gaps, distance, speed, zero_l1, cv_l1, agents = [], [], [], [], [], []
    for start in range(0, len(pairs), 16):
        chunk = pairs[start:start + 16]
        batch = collate_pair_batch(backbone, chunk)
        target = batch.recon_target.numpy().astype(np.float64)  # [N, H, 2], frame of the anchor's last step
        agents.extend(p.num_train_agents for p in chunk)
        zero_l1.extend(np.abs(target).mean(axis=(1, 2)))
        distance.extend(np.linalg.norm(target, axis=-1).mean(axis=1))
        gaps.extend(batch.gap_s.tolist())
        for pair in chunk:
            dt, h = pair.anchor.dt, pair.history
            for k in range(pair.num_train_agents):
                xy = pair.anchor.position[pair.anchor_index[k], :, :2].astype(np.float64)
                velocity = xy[-1] - xy[-2]  # per step, scene frame
                steps_ahead = pair.gap - h + 1 + np.arange(h)  # target step j is this many steps after t+H-1
                predicted = xy[-1] + steps_ahead[:, None] * velocity
                truth = pair.target_xy[k].astype(np.float64)
                cv_l1.append(float(np.linalg.norm(predicted - truth, axis=-1).mean()))
                speed.append(float(np.linalg.norm(velocity) / dt))
    return {"pairs": len(pairs), "training_agents_per_pair": statistics.fmean(agents),
            "gap_s_mean": statistics.fmean(gaps), "gap_s_min": min(gaps), "gap_s_max": max(gaps),
            "target_distance_m": statistics.fmean(distance), "speed_mps": statistics.fmean(speed),
            "zero_prediction_l1": statistics.fmean(zero_l1), "constant_velocity_ade_m": statistics.fmean(cv_l1)}


def batch_mix(shards: list[str], seed: int, shuffle_buffer: int, batch: int = 16) -> dict[str, float]:
    """How mixed the stream's batches of epoch 0 are: the share of batches holding one dataset only, and the mean
    share of a batch's largest dataset (reads only the manifests and the stream order, not the model)."""
    from smartpretrain.train.data.stream import ShardStream

    stream = ShardStream(shards, seed=seed, shuffle_buffer=shuffle_buffer)
    shard_ids, _ = stream.positions()
    datasets = [stream.sets[stream._shard_of[int(i)][0]].manifest["dataset"] for i in shard_ids]
    chunks = [datasets[i:i + batch] for i in range(0, len(datasets), batch)]
    largest = [max(chunk.count(d) for d in set(chunk)) / len(chunk) for chunk in chunks]
    return {"seed": seed, "shuffle_buffer": shuffle_buffer, "batches": len(chunks),
            "single_dataset_batches": round(sum(1 for c in chunks if len(set(c)) == 1) / len(chunks), 3),
            "largest_dataset_share": round(statistics.fmean(largest), 3)}


def run(name: str, sources: tuple[str, ...], shards: dict[str, str], seed: int, steps: int, root: Path
        ) -> list[dict[str, str]]:
    from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain

    folder = root / "runs" / f"{name.replace(' ', '-')}-seed{seed}"
    if not (folder / "summary.json").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        t0, load = time.time(), loadavg()
        config = PretrainConfig(shards=[shards[s] for s in sources], out=str(folder), model=MODEL, max_steps=steps,
                                batch_size=16, lr=1e-3, warmup_steps=max(1, steps // 20),
                                objective_options={"ssl_variant": "paper"},
                                seed=seed, workers=0, log_every=1, checkpoint_every=10**9)
        pretrain(config, progress=False, tensorboard=False)
        shutil.rmtree(folder / "checkpoints", ignore_errors=True)
        (folder / "timing.json").write_text(json.dumps({"wall_s": round(time.time() - t0, 1),
                                                        "loadavg_before": load, "loadavg_after": loadavg()}))
    with (folder / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def column(rows: list[dict[str, str]], name: str) -> list[float]:
    """The column's values by step, NaN where the cell is empty (a source absent from that step)."""
    return [float(r[name]) if r.get(name, "") != "" else math.nan for r in rows]


def quarters(values: list[float], present_only: bool = False) -> dict[str, float]:
    """Mean of the first and of the last quarter of the steps (as pretrain_effect.py's table, there of the rows
    logged every 5 steps), over the steps that have a value; `present_only`: quarters of those steps only (a
    source's first and last quarter of the steps it trained on)."""
    if present_only:
        values = [v for v in values if not math.isnan(v)]
    k = max(1, len(values) // 4)
    head, tail = [v for v in values[:k] if not math.isnan(v)], [v for v in values[-k:] if not math.isnan(v)]
    return {"first": round(statistics.fmean(head), 4) if head else math.nan,
            "last": round(statistics.fmean(tail), 4) if tail else math.nan}


def normalised_trl(rows: list[dict[str, str]], sources: tuple[str, ...], targets: dict[str, Any]) -> list[float]:
    """Each step's TRL over what predicting zeros would score on that step's mix of sources (per-source zero-L1
    weighted by the step's agent counts): a curve that the composition of the batches no longer moves."""
    counts = {s: [0.0 if math.isnan(v) else v for v in column(rows, f"count/{s}")] for s in sources}
    out = []
    for i, trl in enumerate(column(rows, "trl")):
        total = sum(c[i] for c in counts.values())
        out.append(trl / (sum(counts[s][i] * targets[s]["zero_prediction_l1"] for s in sources) / total))
    return out


def summarise(rows: list[dict[str, str]], sources: tuple[str, ...], targets: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {term: quarters(column(rows, term)) for term in ("loss", "tcl", "trl")}
    out["trl_over_zero_prediction"] = quarters(normalised_trl(rows, sources, targets))
    logged_every_5 = [r for r in rows if int(r["step"]) % 5 == 0]
    out["trl_as_pretrain_effect_logs_it"] = quarters(column(logged_every_5, "trl"))
    counts = {s: [0.0 if math.isnan(v) else v for v in column(rows, f"count/{s}")] for s in sources}
    totals = [sum(c[i] for c in counts.values()) for i in range(len(rows))]
    out["per_source"] = {}
    for s in sources:
        share = [c / t for c, t in zip(counts[s], totals)]
        trl = column(rows, f"trl/{s}")
        out["per_source"][s] = {"trl": quarters(trl, True), "tcl": quarters(column(rows, f"tcl/{s}"), True),
                                "trl_over_zero_prediction": quarters([v / targets[s]["zero_prediction_l1"]
                                                                      for v in trl], True),
                                "agent_share": quarters(share),
                                "steps_present": sum(1 for c in counts[s] if c > 0)}
    return out


def plot(curves: dict[str, list[dict[str, str]]], sources_of: dict[str, tuple[str, ...]], targets: dict[str, Any],
         path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(8, 11.5), sharex=True, gridspec_kw={"height_ratios": [3, 3, 3, 2]})
    for ax, term in zip(axes[:2], ("trl", "tcl")):
        for name, rows in curves.items():
            steps = [int(r["step"]) for r in rows]
            style = "k-" if name.startswith("all ") else "k:"
            ax.plot(steps, column(rows, term), style, lw=2, label=f"{name}: {term.upper()} (total)")
            if name.startswith("all "):
                for s in sources_of[name]:
                    ax.plot(steps, column(rows, f"{term}/{s}"), ".-", color=COLORS[s], lw=0.8, ms=4,
                            label=f"{name}: {term}/{s}")
        ax.set_ylabel(term.upper())
        ax.legend(fontsize=7, ncol=2)
    for name, rows in curves.items():
        steps = [int(r["step"]) for r in rows]
        mixed = name.startswith("all ")
        axes[2].plot(steps, normalised_trl(rows, sources_of[name], targets), "k-" if mixed else "k:", lw=2,
                     label=f"{name}: TRL / zero-prediction L1 of the step's mix")
        if mixed:
            for s in sources_of[name]:
                axes[2].plot(steps, [v / targets[s]["zero_prediction_l1"] for v in column(rows, f"trl/{s}")],
                             ".-", color=COLORS[s], lw=0.8, ms=4, label=f"{name}: trl/{s} / its zero-prediction L1")
    axes[2].set_ylabel("TRL relative to\npredicting zeros")
    axes[2].legend(fontsize=7)
    mix = next(name for name in curves if name.startswith("all "))
    rows = curves[mix]
    steps = np.array([int(r["step"]) for r in rows])
    bottom = np.zeros(len(rows))
    for s in sources_of[mix]:
        counts = np.nan_to_num(np.array(column(rows, f"count/{s}")))
        axes[3].bar(steps, counts, bottom=bottom, color=COLORS[s], label=s, width=0.9)
        bottom += counts
    axes[3].set_ylabel(f"{mix}: training\nagents per step")
    axes[3].set_xlabel("optimizer step")
    axes[3].legend(fontsize=7)
    fig.suptitle(f"{MODEL} pre-training (paper SSL variant) on generated data: losses per source dataset")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(result: dict[str, Any]) -> str:
    lines = [f"# Per-source losses of a mixed pre-training ({MODEL}, paper SSL variant, generated data)", "",
             f"Setting: {json.dumps(result['setting'])}.", "",
             "Reconstruction targets per dataset (epoch-0 window pairs, the backbone's frame; no model):", "",
             "| dataset | pairs | training agents / pair | gap t'-t (s) mean [min, max] | target distance (m) | "
             "speed (m/s) | L1 of predicting zeros | constant-velocity ADE (m) |", "|---|---|---|---|---|---|---|---|"]
    for s, t in result["targets"].items():
        lines.append(f"| {s} | {t['pairs']} | {t['training_agents_per_pair']:.1f} | {t['gap_s_mean']:.2f} "
                     f"[{t['gap_s_min']:.1f}, {t['gap_s_max']:.1f}] | {t['target_distance_m']:.2f} | "
                     f"{t['speed_mps']:.2f} | {t['zero_prediction_l1']:.2f} | {t['constant_velocity_ade_m']:.2f} |")
    lines += ["", "Losses, mean of the first / last quarter of the steps (every step logged):", "",
              "| run | seed | loss | TCL | TRL | TRL as pretrain_effect logs it (every 5th step) | "
              "TRL / zero-prediction L1 of the step's mix |", "|---|---|---|---|---|---|---|"]
    for r in result["runs"].values():
        s = r["summary"]
        cells = [f"{s[t]['first']:.2f} → {s[t]['last']:.2f}" for t in ("loss", "tcl", "trl")]
        e = s["trl_as_pretrain_effect_logs_it"]
        z = s["trl_over_zero_prediction"]
        lines.append(f"| {r['variant']} | {r['seed']} | {' | '.join(cells)} | {e['first']:.2f} → {e['last']:.2f} | "
                     f"{z['first']:.2f} → {z['last']:.2f} |")
    lines += ["", "Per source in the mixed runs (TCL, TRL: first / last quarter of the steps that held the source; "
              "agent share: that source's part of the training agents in the first / last quarter of all steps):", "",
              "| run | seed | dataset | steps present | agent share | TCL | TRL | TRL / its "
              "zero-prediction L1 |", "|---|---|---|---|---|---|---|---|"]
    for r in result["runs"].values():
        for s, p in r["summary"]["per_source"].items():
            if len(r["summary"]["per_source"]) < 2:
                continue
            z = p["trl_over_zero_prediction"]
            lines.append(f"| {r['variant']} | {r['seed']} | {s} | {p['steps_present']} | "
                         f"{p['agent_share']['first']:.2f} → {p['agent_share']['last']:.2f} | "
                         f"{p['tcl']['first']:.2f} → {p['tcl']['last']:.2f} | "
                         f"{p['trl']['first']:.2f} → {p['trl']['last']:.2f} | "
                         f"{z['first']:.2f} → {z['last']:.2f} |")
    lines += ["", f"How mixed the {result['setting']['mix']} stream's batches of 16 are (epoch 0; the default "
              "--shuffle-buffer 64 vs one window over the whole epoch):", "",
              "| seed | shuffle buffer | single-dataset batches | mean share of a batch's largest dataset |",
              "|---|---|---|---|"]
    for m in result["batch_mixing"]:
        lines.append(f"| {m['seed']} | {m['shuffle_buffer']} | {m['single_dataset_batches']:.0%} of {m['batches']} | "
                     f"{m['largest_dataset_share']:.2f} |")
    lines += ["", "Wall time per run (s) and load average (1 min, before / after): " + "; ".join(
        f"{r['variant']} seed {r['seed']}: {r['timing'].get('wall_s', '?')} s, "
        f"{r['timing'].get('loadavg_before', ['?'])[0]} / {r['timing'].get('loadavg_after', ['?'])[0]}"
        for r in result["runs"].values()) + f" ({result['setting']['torch_threads']} torch thread).", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (stream order, init)")
    parser.add_argument("--steps", type=int, default=50, help="pre-training steps per run")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "mixed_losses", help="work folder")
    parser.add_argument("--results", type=Path, default=REPO / "bench" / "results", help="where the report goes")
    parser.add_argument("--datasets", choices=tuple(MIXES), default="three",
                        help="the mixed run's sources: AV2 + AV1 + WOMD, or those + Lyft + INTERACTION")
    parser.add_argument("--data", type=Path, default=None,
                        help="folder of the generated sets (default OUT/data; bench/pretrain_effect.py's work-*/data "
                             "holds the same sets)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as pretrain_effect.py's runs
    mix_name, mix_sources, stem = MIXES[args.datasets]
    variants = {"AV2 only": ("argoverse2",), mix_name: mix_sources}
    shards = make_data(args.data or args.out / "data", mix_sources)
    targets = {s: target_stats(path, args.seeds[0]) for s, path in shards.items()}
    print(json.dumps(targets, indent=1), flush=True)
    mix = [shards[s] for s in mix_sources]
    mixing = [batch_mix(mix, seed, buffer) for seed in args.seeds for buffer in (64, len(mix) * PER_DATASET)]
    runs, curves, sources_of = {}, {}, {}
    for seed in args.seeds:
        for name, sources in variants.items():
            rows = run(name, sources, shards, seed, args.steps, args.out)
            folder = args.out / "runs" / f"{name.replace(' ', '-')}-seed{seed}"
            timing = json.loads((folder / "timing.json").read_text()) if (folder / "timing.json").is_file() else {}
            runs[f"{name} seed {seed}"] = {"variant": name, "seed": seed, "summary": summarise(rows, sources, targets),
                                          "timing": timing}
            curves[f"{name} (seed {seed})"] = rows
            sources_of[f"{name} (seed {seed})"] = sources
            print(f"{name} seed {seed}: {json.dumps(runs[f'{name} seed {seed}']['summary'])}", flush=True)
    first = args.seeds[0]
    plot({k: v for k, v in curves.items() if k.endswith(f"(seed {first})")}, sources_of, targets,
         args.results / f"{stem}.png")
    setting = {"model": MODEL, "ssl_variant": "paper", "mix": mix_name, "datasets": list(mix_sources),
               "scenarios_per_dataset": PER_DATASET, "shard_size": SHARD_SIZE,
               "tracks": "complete", "steps": args.steps, "batch": 16, "lr": 1e-3,
               "warmup_steps": max(1, args.steps // 20), "seeds": args.seeds, "torch_threads": 1}
    result = {"setting": setting, "targets": targets, "batch_mixing": mixing, "runs": runs,
              "per_step": {k: [{c: r[c] for c in r if c == "step" or "/" in c or c in ("loss", "tcl", "trl", "lr")}
                               for r in v] for k, v in curves.items()}}
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / f"{stem}.json").write_text(json.dumps(result, indent=1))
    text = markdown(result)
    (args.results / f"{stem}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
