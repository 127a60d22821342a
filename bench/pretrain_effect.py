"""Does SmartPretrain pre-training help? Scratch vs pre-trained HiVT-64, same fine-tune budget, several seeds.

The paper's Table 3 (no pre-training / pre-training on the downstream dataset / on all three datasets), its
data-scaling question one step further (`pt all five`: + Lyft Level 5 + INTERACTION), Table 4 (TCL only / TRL only /
both), plus the effect of converting the pre-training shards with `--tracks complete` vs
`--tracks all`, on generated data that runs on a 2-core laptop. Every pre-trained variant gets the same pre-training
budget (steps, batch, lr); every variant, scratch included, gets the same fine-tune budget on the same labeled AV2
set and is scored on the same AV2 validation set. A seed changes the pre-training seed (weights init, stream order,
window draws) and the fine-tuning seed (decoder init, stream order); the data is the same for every seed, so the
spread over seeds is the training noise the differences have to beat.

Data (fixed data seeds; the validation seed is far from the training ones and disjointness of scenario ids is
checked, not assumed):
- pre-training mix, unlabeled: AV2 train + AV1 train + WOMD training (+ Lyft train, benchmark cut, `--horizon 150`,
  + INTERACTION recordings cut into 40-step cases), `Sizes.pt_per_dataset` scenarios each, converted twice
  (`--tracks complete`, the converter's pre-training default, and `--tracks all`; bench/_pretrain_sets.py). Every
  generator draws scene i from the same (seed, i), so AV2, AV1, WOMD and Lyft scene i share one road network, its
  traffic simulated anew for each length (INTERACTION's junctions are its own generator's). The report says how each
  set fits the backbone's windows (an INTERACTION case of 40 steps holds exactly one pair at H = 20, none at H = 50);
- fine-tuning: the first `Sizes.ft` scenarios of the same AV2 train sample (the paper fine-tunes on the split it
  pre-trained on; here with fewer labels), `--tracks all`;
- validation: `Sizes.val` AV2 val scenarios, `--tracks all`.

Sizes (default run). Measured on this 2-core machine (hivt64, `lane_spacing_m=5`, workers 0, idle machine):
~1.2 s per pre-training step of 16 scenarios on complete-track shards (~2 s on all-track shards), ~0.7 s per
fine-tuning step of 8 scenarios, ~15 s of start-up + evaluation per fine-tune. 3 seeds x (5 pre-trainings + 6
fine-tunings) must fit ~60 min, so the budget is ~20 s per seed for every pre-training step and ~13 s for every
fine-tuning step: P = 50 pre-training steps and F = 120 fine-tuning steps is ~45 min, plus ~2 min of data.
- F = 120 steps of 8 over 160 labeled scenarios (6 epochs), lr 2e-3: measured first, HiVT's own recipe (5e-4,
  batch 16) barely moves in 60 steps (val minFDE 19 m, worse than constant velocity), 2e-3 with batch 8 reaches a
  training loss ~1.5 lower in the same time. A short fine-tune is also where an init can show at all.
- P = 50 steps of 16 = 800 window pairs: a few hundred pre-training steps per variant are not affordable (15
  pre-trainings). 400 scenarios per dataset means the all-three mix (1200) is seen less than once and AV2 alone
  (400) twice: at this budget the data is not the limit, steps are; more scenarios would only cost generation.
- 320 validation scenarios, scored as the AV2 benchmark scores them (the focal track: 320 agents), and on the
  multi-agent set (focal + scored tracks, ~1,100 agents) as a second, less noisy reading.
Generation and conversion take ~2 min (more with Lyft and INTERACTION). `--quick` shrinks everything to a ~1-minute
smoke run (numbers meaningless).

A token backbone (`--model forecast_mae` / `forecast_mae32`) adds its own MAE pre-training as variants (`pt AV2 only,
MAE`, `pt all three, MAE`: the same budget, on whole scenarios instead of window pairs; the MAE reads as many future
steps as the AV2 fine-tuning set has), so the table compares scratch vs MAE vs SmartPretrain on one backbone, the
paper's Table 2 question. Every model gets the same schedule shape here (pre-training warm-up 5% of its steps, no
fine-tuning warm-up: HiVT's own recipes), not its registered recipe's (Forecast-MAE's 10-epoch warm-up would fill
these short budgets).

The table also has a constant-velocity row (no learning) to tell "nothing learned" from "learned, init does not
matter". Per pre-trained encoder it records the first/last pre-training losses and a collapse check: the std over
agents of L2-normalised encoder embeddings (times sqrt(D): ~1 for spread-out embeddings, ~0 for collapse) and the
mean pairwise cosine, on the validation agents, next to a randomly initialised encoder's.

Usage: nice -n 10 .venv/bin/python bench/pretrain_effect.py [--quick] [--seeds 0 1 2] [--out DIR]
Finished runs are cached under OUT/work-<hash of the sizes>/runs/<variant>/seed<k>/result.json; a rerun with the
same settings skips them, so an interrupted run resumes at the unfinished variant.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch
from _common import bench_parser, loadavg
from _pretrain_sets import ALL_FIVE, ALL_THREE, SP_CONVERT, native_sample, pretrain_shards, sh

REPO = Path(__file__).resolve().parent.parent
# The backbone under test (`--model`, `--model-option`): module-level, set once by main() before any run.
DEFAULT_MODEL = "hivt64"
DEFAULT_MODEL_OPTIONS: dict[str, Any] = {"lane_spacing_m": 5.0}  # HiVT on 1 m maps: joined 5 m lane vectors
MODEL = DEFAULT_MODEL
MODEL_OPTIONS: dict[str, Any] = dict(DEFAULT_MODEL_OPTIONS)
TRAIN_SEED, VAL_SEED = 0, 900_001  # data seeds (training seeds are --seeds)


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Data sizes and budgets of one mode (their hash names the cache, so changing one reruns everything)."""

    pt_per_dataset: int
    ft: int
    val: int
    pretrain_steps: int
    finetune_steps: int
    pretrain_batch: int = 16  # scenarios; TCL's negatives are the batch's agents, so not smaller
    finetune_batch: int = 8  # more, smaller steps learn more per second in a short budget
    pretrain_lr: float = 1e-3
    finetune_lr: float = 2e-3  # HiVT's 5e-4 is for 64 epochs; measured: 2e-3 learns far faster in ~100 steps
    main_tracks: str = "complete"

    def key(self) -> str:
        return hashlib.sha256(json.dumps(dataclasses.asdict(self), sort_keys=True).encode()).hexdigest()[:10]


FULL = Sizes(pt_per_dataset=400, ft=160, val=320, pretrain_steps=50, finetune_steps=120)
QUICK = Sizes(pt_per_dataset=48, ft=32, val=32, pretrain_steps=6, finetune_steps=6)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row: no pre-training, or pre-training on `sources` shards converted with `tracks`, with TCL/TRL."""

    name: str
    sources: tuple[str, ...] = ()
    tracks: str = "complete"
    tcl: bool = True
    trl: bool = True
    ssl_variant: str = "paper"
    pair_sampling: str = "uniform"
    objective: str = "smartpretrain"  # or "mae": the model's own masked autoencoder (token backbones only)

    @property
    def pretrained(self) -> bool:
        return bool(self.sources)

    def objective_options(self) -> dict:
        """The run's objective options (TCL/TRL, variant and pairs are SmartPretrain's; the MAE's at defaults)."""
        if self.objective != "smartpretrain":
            return {}
        return {"tcl": self.tcl, "trl": self.trl, "ssl_variant": self.ssl_variant,
                "pair_sampling": self.pair_sampling}


ALL3, ALL5 = ALL_THREE, ALL_FIVE


def token_backbone() -> bool:
    """Whether MODEL exposes tokens for the MAE objective (Forecast-MAE): then its MAE variants run too."""
    from smartpretrain.train.backbones import build
    from smartpretrain.train.backbones.base import MaskedTokenBackbone

    return isinstance(build(MODEL, **MODEL_OPTIONS), MaskedTokenBackbone)


def variants(main_tracks: str) -> list[Variant]:
    other = "all" if main_tracks == "complete" else "complete"
    mae = [Variant("pt AV2 only, MAE", ("argoverse2",), main_tracks, objective="mae"),
           Variant("pt all three, MAE", ALL3, main_tracks, objective="mae")] if token_backbone() else []
    return [
        Variant("scratch"),
        Variant("pt AV2 only", ("argoverse2",), main_tracks),
        Variant("pt all three", ALL3, main_tracks),
        Variant("pt all five", ALL5, main_tracks),
        Variant("pt all three, TCL only", ALL3, main_tracks, trl=False),
        Variant("pt all three, TRL only", ALL3, main_tracks, tcl=False),
        Variant(f"pt all three, --tracks {other}", ALL3, other),
        Variant("pt all three, released SSL variant", ALL3, main_tracks, ssl_variant="released"),
        Variant("pt all three, anchor-first pairs", ALL3, main_tracks, pair_sampling="anchor-first"),
        *mae,
    ]


# Run first on every seed (a run cut short still has these): scratch vs SmartPretrain, and the MAE beside them.
HEADLINE = ("scratch", "pt all three", "pt all five", "pt AV2 only", "pt AV2 only, MAE")


def slug(name: str) -> str:
    """Folder-safe name: "pt all three, --tracks all" → "pt-all-three-tracks-all"."""
    return "-".join("".join(c if c.isalnum() else " " for c in name.lower()).split())


# --- data ------------------------------------------------------------------------------------------------------


def av2_ids(split_dir: Path) -> set[str]:
    return {p.name for p in split_dir.iterdir() if p.is_dir()}


def make_labelled(root: Path, sizes: Sizes) -> dict[str, Any]:
    """The fine-tuning and validation sets, once (`done.json` marks them finished), with the id checks."""
    marker = root / "done.json"
    if marker.is_file():
        return json.loads(marker.read_text())
    t0 = time.time()
    native = root / "native"
    labeled = root / "shards-labeled"
    for stale in (native / "ft-av2", native / "val-av2", labeled):
        shutil.rmtree(stale, ignore_errors=True)  # an unfinished earlier attempt (the pre-training sets are kept)
    pt_native = native_sample(root, "argoverse2", sizes.pt_per_dataset, TRAIN_SEED)
    # the labeled set: the first FT scenarios of the same AV2 sample (scenario i depends only on (seed, i))
    sh(SP_CONVERT, "sample", "argoverse2", "--out", str(native / "ft-av2"), "--scenarios", str(sizes.ft),
       "--seed", str(TRAIN_SEED), "-q")
    sh(SP_CONVERT, "sample", "argoverse2", "--out", str(native / "val-av2"), "--scenarios", str(sizes.val),
       "--seed", str(VAL_SEED), "--split", "val", "-q")
    pt_ids, ft_ids = av2_ids(pt_native / "train"), av2_ids(native / "ft-av2" / "train")
    val_ids = av2_ids(native / "val-av2" / "val")
    checks = {"pt_av2": len(pt_ids), "ft": len(ft_ids), "val": len(val_ids),
              "ft_subset_of_pt": ft_ids <= pt_ids, "val_shared_with_train": len(val_ids & (pt_ids | ft_ids))}
    if checks["val_shared_with_train"] or not checks["ft_subset_of_pt"] or len(val_ids) != sizes.val:
        raise RuntimeError(f"data split check failed: {checks}")
    common = ["--shard-size", "64", "-q"]
    sh(SP_CONVERT, "argoverse2", str(native / "ft-av2" / "train"), "--out", str(labeled), "--tracks", "all", *common)
    sh(SP_CONVERT, "argoverse2", str(native / "val-av2" / "val"), "--out", str(labeled), "--tracks", "all", *common)
    info = {"finetune": str(labeled / "argoverse2" / "train"), "val": str(labeled / "argoverse2" / "val"),
            "checks": checks, "seconds": round(time.time() - t0, 1)}
    marker.write_text(json.dumps(info, indent=2))
    return info


def make_data(root: Path, sizes: Sizes) -> dict[str, Any]:
    """Every set the variants read: the labelled AV2 sets and the five pre-training sets under both track
    policies (bench/_pretrain_sets.py: made once each, so a folder made before Lyft and INTERACTION gains only
    those). Returns shard paths and the id checks."""
    info = make_labelled(root, sizes)
    t0 = time.time()
    info["pretrain"] = pretrain_shards(root, ALL5, ("complete", "all"), sizes.pt_per_dataset, TRAIN_SEED)
    info["pretrain_sets_seconds_this_run"] = round(time.time() - t0, 1)
    return info


def window_fit(shards: dict[str, str], history: int) -> dict[str, Any]:
    """Per pre-training set, how its scenarios fit the backbone's windows: native steps, the number of (t, t')
    window pairs a scenario allows (K(K+1)/2 with K = N - 2H + 1), and the epoch-0 pairs drawn and skipped."""
    from smartpretrain.train.data.pairs import WindowPairs
    from smartpretrain.train.data.stream import ShardStream

    out: dict[str, Any] = {}
    for dataset, path in shards.items():
        steps = [s.num_native_steps for s in ShardStream([path], shuffle_buffer=1)]
        choices = [max(n - 2 * history + 1, 0) * (max(n - 2 * history + 1, 0) + 1) // 2 for n in steps]
        pairs = WindowPairs(ShardStream([path], shuffle_buffer=1), history, seed=0)
        drawn = sum(1 for _ in pairs)
        out[dataset] = {"scenarios": len(steps), "native_steps": [min(steps), max(steps)],
                        "window_pairs_per_scenario": [min(choices), max(choices)], "pairs_drawn_epoch0": drawn,
                        "skipped": dict(pairs.skipped)}
    return out


# --- training ----------------------------------------------------------------------------------------------------


def csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def loss_trend(metrics_csv: Path) -> dict[str, Any]:
    """First and last logged values of each pre-training loss (is it going down at all?)."""
    rows = csv_rows(metrics_csv)
    out: dict[str, Any] = {}
    for key in ("loss", "tcl", "trl", "future_loss", "history_loss", "lane_loss"):
        values = [float(r[key]) for r in rows if r.get(key) not in (None, "")]
        if values:
            k = max(1, len(values) // 4)
            out[key] = {"first": round(statistics.fmean(values[:k]), 4),
                        "last": round(statistics.fmean(values[-k:]), 4)}
    return out


def val_scenarios(val: str, limit: int = 64) -> list:
    from smartpretrain.train.data.stream import ShardStream

    out = []
    for scenario in ShardStream([val], shuffle_buffer=1):
        out.append(scenario)
        if len(out) == limit:
            break
    return out


@torch.no_grad()
def embedding_spread(encoder: str | None, scenarios: list, seed: int) -> dict[str, float]:
    """Collapse check on the scored agents' encoder embeddings: sqrt(D) x mean per-dim std of the L2-normalised
    embeddings (~1 spread out, ~0 collapsed), mean pairwise cosine, and the raw norm."""
    from smartpretrain.train.tasks.export import load_encoder
    from smartpretrain.train.tasks.finetune import build_backbone

    torch.manual_seed(seed)
    backbone = build_backbone(MODEL, None, 60, MODEL_OPTIONS)
    if encoder is not None:
        load_encoder(backbone, encoder)
    backbone.eval()
    from smartpretrain.train.tasks.scoring import scored_rows

    batch = backbone.collate([backbone.featurize(s) for s in scenarios])
    h = backbone.encode(batch)[torch.from_numpy(scored_rows(backbone.agent_index(batch), scenarios, "multi-agent"))]
    z = torch.nn.functional.normalize(h, dim=-1)
    cos = z @ z.T
    n = z.shape[0]
    off = (cos.sum() - cos.diagonal().sum()) / max(n * (n - 1), 1)
    return {"agents": n, "std_normalised_x_sqrtD": round(float(z.std(dim=0).mean() * math.sqrt(z.shape[1])), 4),
            "mean_pairwise_cos": round(float(off), 4), "mean_norm": round(float(h.norm(dim=-1).mean()), 4)}


def constant_velocity(val: str, scored: str = "benchmark") -> dict[str, float]:
    """minADE/minFDE/MR of the constant-velocity baseline (no learning; train/tasks/constant_velocity.py) on the
    agents and horizon a model is scored on."""
    from smartpretrain.train.tasks.constant_velocity import evaluate_constant_velocity

    return evaluate_constant_velocity([val], scored=scored)[val]


def run_variant(variant: Variant, seed: int, sizes: Sizes, data: dict[str, Any], root: Path,
                probe: list, branch: str = "momentum") -> dict[str, Any]:
    """Pre-train (if any), export the `branch` encoder, fine-tune, evaluate; cached in result.json."""
    from smartpretrain.train.tasks.evaluate import evaluate
    from smartpretrain.train.tasks.export import export_encoder
    from smartpretrain.train.tasks.finetune import FinetuneConfig, finetune
    from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain

    folder = root / slug(variant.name) / f"seed{seed}"
    result_file = folder / "result.json"
    if result_file.is_file():
        return json.loads(result_file.read_text())
    if folder.exists():
        shutil.rmtree(folder)  # an unfinished earlier attempt: redo it whole
    folder.mkdir(parents=True)
    result: dict[str, Any] = {"variant": variant.name, "seed": seed, "spec": dataclasses.asdict(variant),
                              "loadavg_before": loadavg()}
    encoder = None
    t0 = time.time()
    if variant.pretrained:
        shards = [data["pretrain"][variant.tracks][s] for s in variant.sources]
        # The MAE reads whole scenarios: the fine-tuning set's (AV2's) future length for every set (longer WOMD
        # futures cut, AV1's shorter ones padded as unobserved), not that of whichever set the stream opens with.
        options = dict(MODEL_OPTIONS)
        if variant.objective == "mae":
            from smartpretrain.train.data.downstream import future_steps_of
            from smartpretrain.train.tasks.horizons import first_scenario

            options["future_steps"] = future_steps_of(first_scenario([data["finetune"]]))
        config = PretrainConfig(shards=shards, out=str(folder / "pretrain"), model=MODEL,
                                max_steps=sizes.pretrain_steps, batch_size=sizes.pretrain_batch, lr=sizes.pretrain_lr,
                                warmup_steps=max(1, sizes.pretrain_steps // 20),
                                objective=variant.objective, objective_options=variant.objective_options(),
                                seed=seed,
                                workers=0, log_every=5, checkpoint_every=10**9, model_options=options)
        summary = pretrain(config, progress=False)
        encoder = str(export_encoder(folder / "pretrain", folder / "encoder.pt",
                                     "online" if variant.objective == "mae" else branch))
        result["pretrain"] = {"steps": summary.get("steps"), "seconds": round(time.time() - t0, 1),
                              "losses": loss_trend(folder / "pretrain" / "metrics.csv")}
        result["embedding_spread"] = embedding_spread(encoder, probe, seed)
        shutil.rmtree(folder / "pretrain" / "checkpoints", ignore_errors=True)  # the encoder file is what we keep
    t1 = time.time()
    ft = FinetuneConfig(shards=[data["finetune"]], out=str(folder / "finetune"), model=MODEL, init=encoder,
                        max_steps=sizes.finetune_steps, batch_size=sizes.finetune_batch, lr=sizes.finetune_lr,
                        warmup_steps=0, seed=seed, workers=0, log_every=5, checkpoint_every=10**9,
                        model_options=dict(MODEL_OPTIONS))
    summary = finetune(ft, progress=False)
    rows = csv_rows(folder / "finetune" / "metrics.csv")
    result["finetune"] = {"steps": summary.get("steps"), "seconds": round(time.time() - t1, 1),
                          "loss_first": float(rows[0]["loss"]), "loss_last": float(rows[-1]["loss"]),
                          "init": summary.get("init")}
    result["val"] = evaluate(folder / "finetune", [data["val"]], progress=False)[data["val"]]
    result["val_multi_agent"] = evaluate(folder / "finetune", [data["val"]], progress=False,
                                         scored="multi-agent")[data["val"]]
    result["seconds"] = round(time.time() - t0, 1)
    result["loadavg_after"] = loadavg()
    result_file.write_text(json.dumps(result, indent=2))
    return result


# --- report ------------------------------------------------------------------------------------------------------

METRICS = ("minADE@6", "minFDE@6", "MR@6")


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else float("nan"))


def run_costs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean wall seconds of the runs' pre-training and fine-tuning, per step, and the load range they ran at."""
    pre = [r["pretrain"]["seconds"] for r in runs if r.get("pretrain")]
    ft = [r["finetune"]["seconds"] for r in runs]
    loads = [x for r in runs for x in (r.get("loadavg_before", [None])[0], r.get("loadavg_after", [None])[0])
             if x is not None]
    out: dict[str, Any] = {"finetune_s": statistics.fmean(ft),
                           "finetune_s_per_step": statistics.fmean(r["finetune"]["seconds"] / r["finetune"]["steps"]
                                                                   for r in runs),
                           "load": f"{min(loads):.1f}-{max(loads):.1f}" if loads else "?"}
    if pre:
        out["pretrain_s"] = statistics.fmean(pre)
        out["pretrain_s_per_step"] = statistics.fmean(r["pretrain"]["seconds"] / r["pretrain"]["steps"]
                                                      for r in runs if r.get("pretrain"))
    return out


def summarise(results: list[dict[str, Any]], order: list[str], cv: dict[str, float],
              cv_multi: dict[str, float]) -> dict[str, Any]:
    """Per variant: mean/std of each metric over seeds, and minFDE's relative change vs scratch (of the means,
    and paired per seed: the same seed's scratch run, whose data order matches)."""
    by: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by.setdefault(r["variant"], []).append(r)
    scratch = {r["seed"]: r["val"]["minFDE@6"] for r in by.get("scratch", [])}
    base = statistics.fmean(scratch.values()) if scratch else float("nan")
    rows: dict[str, Any] = {}
    costs: dict[str, Any] = {}
    for name in order:
        runs = sorted(by.get(name, []), key=lambda r: r["seed"])
        if not runs:
            continue
        row: dict[str, Any] = {"seeds": [r["seed"] for r in runs]}
        for m in METRICS:
            row[m] = mean_std([r["val"][m] for r in runs])
        row["minFDE_change_vs_scratch"] = row["minFDE@6"][0] / base - 1.0 if scratch else float("nan")
        paired = [r["val"]["minFDE@6"] / scratch[r["seed"]] - 1.0 for r in runs if r["seed"] in scratch]
        row["minFDE_change_paired"] = mean_std(paired) if paired else (float("nan"), float("nan"))
        multi = {r["seed"]: r["val_multi_agent"]["minFDE@6"] for r in by.get("scratch", [])}
        row["multi_agent_minFDE@6"] = mean_std([r["val_multi_agent"]["minFDE@6"] for r in runs])
        paired_multi = [r["val_multi_agent"]["minFDE@6"] / multi[r["seed"]] - 1.0 for r in runs if r["seed"] in multi]
        row["multi_agent_minFDE_change_paired"] = (mean_std(paired_multi) if paired_multi
                                                   else (float("nan"), float("nan")))
        if runs[0].get("pretrain"):
            row["pretrain_losses_seed0"] = runs[0]["pretrain"]["losses"]
            row["embedding_spread_seed0"] = runs[0]["embedding_spread"]
        row["finetune_loss_last"] = mean_std([r["finetune"]["loss_last"] for r in runs])
        rows[name] = row
        costs[name] = run_costs(runs)
    return {"variants": rows, "costs": costs, "constant_velocity": {m: cv[m] for m in METRICS},
            "constant_velocity_multi_agent": {m: cv_multi[m] for m in METRICS}}


def fmt(pair: tuple[float, float], digits: int = 3) -> str:
    mean, std = pair
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if not math.isnan(std) else f"{mean:.{digits}f}"


def markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    lines = [f"# Pre-training effect ({MODEL}, generated data, {meta['mode']} mode, "
             f"{meta.get('encoder_branch', 'momentum')} encoder)", "",
             f"Sizes: {json.dumps(meta['sizes'])}; seeds {meta['seeds']}; model_options {json.dumps(MODEL_OPTIONS)}.",
             "", "Scored set: the AV2 benchmark's (the focal track); the last two columns on the multi-agent set "
             "(focal + scored tracks).", "",
             "| variant | seeds | minADE@6 | minFDE@6 | MR@6 | minFDE vs scratch (means) | paired per seed | "
             "multi-agent minFDE@6 | paired per seed |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, row in summary["variants"].items():
        change = row["minFDE_change_vs_scratch"]
        paired = row["minFDE_change_paired"]
        paired_multi = row["multi_agent_minFDE_change_paired"]
        lines.append(f"| {name} | {len(row['seeds'])} | {fmt(row['minADE@6'])} | {fmt(row['minFDE@6'])} | "
                     f"{fmt(row['MR@6'])} | {change * 100:+.1f}% | "
                     f"{fmt((paired[0] * 100, paired[1] * 100), 1)}% | {fmt(row['multi_agent_minFDE@6'])} | "
                     f"{fmt((paired_multi[0] * 100, paired_multi[1] * 100), 1)}% |")
    cv, cv_multi = summary["constant_velocity"], summary["constant_velocity_multi_agent"]
    lines.append(f"| constant velocity (no learning) | - | {cv['minADE@6']:.3f} | {cv['minFDE@6']:.3f} | "
                 f"{cv['MR@6']:.3f} | | | {cv_multi['minFDE@6']:.3f} | |")
    lines += ["", "Pre-training losses (seed 0, mean of the first / last quarter of the logged steps) and the collapse "
              "check (sqrt(D) x std of normalised embeddings over validation agents; ~1 spread, ~0 collapsed):", "",
              "| variant | loss | TCL | TRL | MAE future / history / lane | spread | mean cos |",
              "|---|---|---|---|---|---|---|"]
    if "random_encoder_spread" in meta:
        s = meta["random_encoder_spread"]
        lines.append(f"| random init | | | | | {s['std_normalised_x_sqrtD']:.3f} | {s['mean_pairwise_cos']:.3f} |")
    for name, row in summary["variants"].items():
        if "pretrain_losses_seed0" not in row:
            continue
        los, s = row["pretrain_losses_seed0"], row["embedding_spread_seed0"]
        cells = ["off" if k not in los or los[k]["first"] == los[k]["last"] == 0.0
                 else f"{los[k]['first']:.2f} → {los[k]['last']:.2f}" for k in ("loss", "tcl", "trl")]
        mae = [f"{los[k]['first']:.2f} → {los[k]['last']:.2f}" for k in ("future_loss", "history_loss", "lane_loss")
               if k in los]
        cells.append(" / ".join(mae) if mae else "off")
        lines.append(f"| {name} | {' | '.join(cells)} | {s['std_normalised_x_sqrtD']:.3f} | "
                     f"{s['mean_pairwise_cos']:.3f} |")
    if "windows" in meta:
        lines += ["", f"How each pre-training set fits the backbone's windows (history H = {meta['history_steps']}; "
                  "window pairs a scenario allows: K(K+1)/2, K = N - 2H + 1; epoch 0's pairs drawn and skipped):", "",
                  "| set | scenarios | native steps N | window pairs per scenario | pairs drawn | skipped |",
                  "|---|---|---|---|---|---|"]
        for name, w in meta["windows"].items():
            steps, choices = w["native_steps"], w["window_pairs_per_scenario"]
            lines.append(f"| {name} | {w['scenarios']} | {steps[0]}-{steps[1]} | {choices[0]}-{choices[1]} | "
                         f"{w['pairs_drawn_epoch0']} | {json.dumps(w['skipped']) if w['skipped'] else 0} |")
    lines += ["", "Cost per run (mean over seeds; s per step includes start-up; 1-min load average before / after):",
              "", "| variant | pre-training s | s/step | fine-tune s | s/step | load before / after |",
              "|---|---|---|---|---|---|"]
    for name, cost in summary.get("costs", {}).items():
        pre = (f"{cost['pretrain_s']:.0f} | {cost['pretrain_s_per_step']:.2f}" if cost.get("pretrain_s") is not None
               else "- | -")
        lines.append(f"| {name} | {pre} | {cost['finetune_s']:.0f} | {cost['finetune_s_per_step']:.2f} | "
                     f"{cost['load']} |")
    lines += ["", f"Wall time: {meta['wall_s']:.0f} s ({meta['machine']}); load average at start "
              f"{meta.get('loadavg_start')}, at the report {meta.get('loadavg_report')}."]
    return "\n".join(lines) + "\n"


def write_report(out: Path, results: list[dict[str, Any]], meta: dict[str, Any], cv: dict[str, float],
                 cv_multi: dict[str, float], sizes: Sizes, t0: float) -> str:
    """results.json + results.md from the runs so far; returns the Markdown."""
    meta = {**meta, "wall_s": time.time() - t0, "runs_done": len(results), "loadavg_report": loadavg()}
    summary = summarise(results, [v.name for v in variants(sizes.main_tracks)], cv, cv_multi)
    out.mkdir(parents=True, exist_ok=True)
    # one report per backbone setting: runs of two models sharing OUT (and its data) do not overwrite each other
    stem = "results" if meta["model"] == [DEFAULT_MODEL, DEFAULT_MODEL_OPTIONS] else f"results-{meta['model_key']}"
    (out / f"{stem}.json").write_text(json.dumps({"meta": meta, **summary, "runs": results}, indent=2))
    text = markdown(summary, meta)
    (out / f"{stem}.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = bench_parser(
        "Scratch vs SmartPretrain-pre-trained backbones (HiVT-64 by default) fine-tuned on generated AV2 with the "
        "same budget: pre-training on AV2 only / all three formats, TCL only / TRL only, --tracks complete vs all, "
        "the released SSL variant, anchor-first pairs. Writes OUT/results.json and OUT/results.md; finished runs are "
        "cached under OUT/work-*/runs.")
    parser.add_argument("--quick", action="store_true", help="tiny data and budgets (smoke test; numbers meaningless)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                        help="training seeds (each sets the pre-train and fine-tune seed)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default bench/out/pretrain_effect, or bench/out/pretrain_effect-quick)")
    parser.add_argument("--branch", choices=("auto", "momentum", "online"), default="auto",
                        help="encoder branch to fine-tune from (as `sp-train export-encoder`: auto = momentum unless "
                             "the EMA is still mostly its random init, which at 50 steps it is (~91%%) -> online)")
    parser.add_argument("--only", nargs="+", default=None, help="run only these variants (slugs, e.g. scratch)")
    parser.add_argument("--model", default=DEFAULT_MODEL, help="backbone preset (sp-train models)")
    parser.add_argument("--model-option", action="append", default=None, metavar="KEY=VALUE",
                        help=f"backbone option, repeatable (default for {DEFAULT_MODEL}: "
                             f"{json.dumps(DEFAULT_MODEL_OPTIONS)}; none for other models)")
    args = parser.parse_args(argv)
    global MODEL, MODEL_OPTIONS
    MODEL = args.model
    MODEL_OPTIONS = (dict(DEFAULT_MODEL_OPTIONS) if args.model_option is None and MODEL == DEFAULT_MODEL else
                     {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.model_option or ())})
    sizes = QUICK if args.quick else FULL
    out = args.out or REPO / "bench" / "out" / ("pretrain_effect-quick" if args.quick else "pretrain_effect")
    # "auto" resolves to online at these budgets (the EMA keeps ~91% of its init after 50 steps): same cache
    branch = "online" if args.branch == "auto" else args.branch
    work = out / (f"work-{sizes.key()}" + ("" if branch == "momentum" else f"-{branch}"))
    if (MODEL, MODEL_OPTIONS) != (DEFAULT_MODEL, DEFAULT_MODEL_OPTIONS):  # the same data, runs of their own
        model_key = hashlib.sha256(json.dumps([MODEL, MODEL_OPTIONS], sort_keys=True).encode()).hexdigest()[:8]
        work = work.with_name(f"{work.name}-{MODEL}-{model_key}")
    t0 = time.time()
    data = make_data(out / (f"work-{sizes.key()}" + ("" if branch == "momentum" else f"-{branch}")) / "data", sizes)
    print(f"data ready ({data['seconds']} s when made): {json.dumps(data['checks'])}", flush=True)
    probe = val_scenarios(data["val"])
    from smartpretrain.train.tasks.pretrain import PretrainConfig

    history = PretrainConfig(shards=[], model=MODEL, model_options=dict(MODEL_OPTIONS)).backbone().history_steps
    todo = variants(sizes.main_tracks)
    if args.only:
        todo = [v for v in todo if slug(v.name) in args.only]
    # scratch and the main pre-trained variant on every seed first, then the ablations seed-major: a run cut short
    # still has the headline comparison over all seeds
    head = [v for v in todo if v.name in HEADLINE]
    rest = [v for v in todo if v not in head]
    plan = [(s, v) for s in args.seeds for v in head] + [(s, v) for s in args.seeds for v in rest]
    cv, cv_multi = constant_velocity(data["val"]), constant_velocity(data["val"], "multi-agent")
    meta: dict[str, Any] = {"mode": "quick" if args.quick else "default", "sizes": dataclasses.asdict(sizes),
                            "model": [MODEL, MODEL_OPTIONS], "model_key": work.name.removeprefix("work-"),
                            "encoder_branch": branch,
                            "seeds": args.seeds, "machine": f"{torch.get_num_threads()} torch threads, CPU",
                            "random_encoder_spread": embedding_spread(None, probe, 0), "data_checks": data["checks"],
                            "loadavg_start": loadavg(), "history_steps": history,
                            "windows": window_fit(data["pretrain"][sizes.main_tracks], history)}
    results: list[dict[str, Any]] = []
    text = ""
    for seed, variant in plan:
        r = run_variant(variant, seed, sizes, data, work / "runs", probe, branch)
        results.append(r)
        print(f"[{time.time() - t0:6.0f} s] {variant.name:32s} seed {seed}: "
              + "  ".join(f"{m} {r['val'][m]:.3f}" for m in METRICS) + f"  ({r['seconds']:.0f} s)", flush=True)
        # after every run, from every cached run of these settings and seeds: partial results survive a cut,
        # and `--only` reruns still report the whole table
        cached = [json.loads(p.read_text()) for p in sorted((work / "runs").glob("*/seed*/result.json"))]
        text = write_report(out, [c for c in cached if c["seed"] in args.seeds], meta, cv, cv_multi, sizes, t0)
    print("\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
