"""Pre-training step vs a supervised step of the same backbone on the same scenarios, and peak memory.

Both steps run on the same B generated AV2 scenarios: the supervised step on their downstream samples (history
ending at the current step, the 60-step future as label: forward + HiVT loss + backward + AdamW), the SmartPretrain
step on one window pair of each (online encoder + heads with gradients, momentum encoder without, TCL + TRL,
backward, AdamW, EMA). Each kind runs in a fresh child process so that its peak memory (RSS on CPU,
max_memory_allocated on CUDA) is its own; times are the median of the timed steps after warm-up steps.

Usage: .venv/bin/python bench/pretrain_step.py [--model hivt64] [--model-option lane_spacing_m=5] [--batch 16]
       [--steps 5] [--device cpu] [--precision auto] [--compile] [--objectives supervised ssl mae] [--profile]
Target (issue 5): pre-training step <= 1.6x the supervised step.

`--profile`: after the timed steps, one more step of each kind under torch.profiler: the share of the step spent
building radius graphs (every radius / radius_graph call of the backbone, however it imported them) and the
operators that dominate.

`--matrix KINDS:PRECISIONS:COMPILE` (e.g. `supervised,ssl:bf16,fp32:off`) measures every combination in one
process instead (the data made once; peak memory per combination from CUDA's reset peak counters, so on the CPU
it is the process's peak so far), one JSON line each and `--json` for all: what bench/gpu_check.sh runs. Steps
go through the training loop's own `train_step` (autocast, fp32 losses, the fp16 scaler, fused AdamW on CUDA).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from _common import bench_parser

KINDS = ("supervised", "ssl", "mae")
LABELS = {"supervised": "supervised step", "ssl": "SmartPretrain step", "mae": "MAE step"}

PROFILED_GRAPH_FUNCTIONS = ("radius", "radius_graph")


def label_graph_functions() -> None:
    """Wrap the shared radius-graph functions, in every module that imported them, in a profiler range."""
    from smartpretrain.train.backbones.layers import graph

    originals = {name: getattr(graph, name) for name in PROFILED_GRAPH_FUNCTIONS}

    def labelled(name: str, function):
        def call(*args, **kwargs):
            with torch.profiler.record_function(f"graph.{name}"):
                return function(*args, **kwargs)
        return call

    for module in list(sys.modules.values()):
        for name, function in originals.items():
            if getattr(module, name, None) is function:
                setattr(module, name, labelled(name, function))


def profile_step(step, device: torch.device) -> dict:
    """One step under the profiler: total, time inside radius graphs, and the top operators by self time."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        with torch.profiler.record_function("bench.step"):
            step()
        if device.type == "cuda":
            torch.cuda.synchronize()
    events = prof.key_averages()
    total = next(e.cpu_time_total for e in events if e.key == "bench.step")
    graphs = sum(e.cpu_time_total for e in events if e.key.startswith("graph."))
    ops = sorted((e for e in events if e.key.startswith("aten::")), key=lambda e: e.self_cpu_time_total,
                 reverse=True)[:8]
    return {"total_ms": total / 1e3, "graph_ms": graphs / 1e3,
            "top_ops": [(e.key, e.self_cpu_time_total / 1e3) for e in ops]}


def scenarios(count: int, seed: int) -> list:
    from smartpretrain.convert.argoverse2.read import read_scenario
    from smartpretrain.convert.argoverse2.write import write_sample
    from smartpretrain.convert.config import ConvertConfig

    with tempfile.TemporaryDirectory() as tmp:
        paths = write_sample(Path(tmp) / "train", count, seed, progress=False)
        config = ConvertConfig("argoverse2", track_filter="all")
        return [read_scenario(p, "train", config)[0] for p in paths]


def model_options(items: list[str]) -> dict:
    """["lane_spacing_m=5", "ssl_embedding=agent"] → {"lane_spacing_m": 5, "ssl_embedding": "agent"} (values as
    JSON, else as the string, as `sp-train --model-option`)."""
    def value_of(text: str) -> object:
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return text

    return {key: value_of(value) for key, value in (item.split("=", 1) for item in items)}


def _batches(args: argparse.Namespace) -> tuple[list, int]:
    """The generated scenarios and their future length (once per process)."""
    data = scenarios(args.batch, seed=5)
    return data, data[0].num_native_steps - data[0].current_step - 1


def run_kind(kind: str, args: argparse.Namespace, precision: str | None = None, compiled: bool | None = None,
             data: tuple[list, int] | None = None) -> dict:
    from smartpretrain.train.backbones import build
    from smartpretrain.train.backbones.registry import pretrain_options
    from smartpretrain.train.data.pair_batch import collate_pair_batch
    from smartpretrain.train.data.pairs import pair_rng
    from smartpretrain.train.data.views import draw_window_starts, pair_at
    from smartpretrain.train.runtime.loop import train_step
    from smartpretrain.train.runtime.optim import build_optimizer
    from smartpretrain.train.runtime.precision import Precision, enable_tf32, resolve_precision
    from smartpretrain.train.ssl.objective import SmartPretrainObjective
    from smartpretrain.train.ssl.wrapper import SmartPretrain
    from smartpretrain.train.tasks.finetune import FinetuneObjective

    precision = args.precision if precision is None else precision
    compiled = args.compile if compiled is None else compiled
    torch.manual_seed(0)
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    scenes, future = data if data is not None else _batches(args)
    options = {"future_steps": future, **model_options(args.model_option)}
    if kind == "ssl":  # what `sp-train pretrain` builds (HPNet: one mode token)
        options = {**pretrain_options(args.model), **options}
    backbone = build(args.model, **options)
    if kind == "mae":
        from smartpretrain.train.mae.model import MaskedAutoencoder
        from smartpretrain.train.mae.objective import MAEObjective, collate_scenes

        model = MaskedAutoencoder(backbone).to(device)
        objective = MAEObjective(model)
        batch = collate_scenes(backbone, scenes)
        agents = int(batch.scenes.num_agents)
    elif kind == "supervised":
        model = backbone.to(device)
        objective = FinetuneObjective(backbone)
        batch = backbone.collate([backbone.featurize(s) for s in scenes])
        agents = int(batch.num_agents)
    else:
        pairs = []
        for s in scenes:
            starts = draw_window_starts(s.num_native_steps, backbone.history_steps, pair_rng(0, 0, s))
            pairs.append(pair_at(s, starts[0], starts[1], backbone.history_steps))
        pairs = [p for p in pairs if p is not None]
        model = SmartPretrain(backbone).to(device)
        objective = SmartPretrainObjective(model, seed=0)
        batch = collate_pair_batch(backbone, pairs)
        agents = int(batch.anchor.num_agents)
    batch = objective.move(batch, device)  # once: the step times the model, the pipeline bench the input
    chosen = Precision(resolve_precision(precision, device), device)
    enable_tf32(device)
    trained = torch.compile(model, dynamic=True) if compiled else model
    optimizer, _, _ = build_optimizer([model], lr=1e-4, weight_decay=1e-4, total_steps=1000, warmup_steps=0,
                                      fused=device.type == "cuda")
    model.train()
    times, first_s = [], None
    for i in range(args.warmup + args.steps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        train_step(objective, trained, batch, device, chosen, optimizer)
        objective.after_step(i + 1, 1000)
        if device.type == "cuda":
            torch.cuda.synchronize()
        elapsed = time.perf_counter() - start
        if i == 0:
            first_s = elapsed  # with --compile: the compilation
        if i >= args.warmup:
            times.append(elapsed)
    if device.type == "cuda":
        peak_mb = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    median_s = statistics.median(times)
    result = {"model": args.model, "kind": kind, "precision": chosen.name, "compile": bool(compiled),
              "batch": args.batch, "median_s": median_s, "steps_per_s": 1.0 / median_s, "first_step_s": first_s,
              "peak_mb": peak_mb, "agents": agents, "params": sum(p.numel() for p in backbone.parameters()),
              "device": str(device)}
    if getattr(args, "profile", False):
        label_graph_functions()
        result["profile"] = profile_step(lambda: train_step(objective, trained, batch, device, chosen, optimizer),
                                         device)
    return result


def _short(message: str, head: int = 300, tail: int = 1500) -> str:
    """A long error's start (what failed) and end (a compiler's own message comes last)."""
    return message if len(message) <= head + tail else f"{message[:head]} [...] {message[-tail:]}"


def run_matrix(args: argparse.Namespace) -> list[dict]:
    """Every (kind, precision, compile) of `--matrix` in this process; a failure is recorded, not fatal."""
    kinds, precisions, compiles = (part.split(",") for part in args.matrix.split(":"))
    data = _batches(args)
    results = []
    for compiled in compiles:
        for precision in precisions:
            for kind in kinds:
                try:
                    result = run_kind(kind, args, precision, compiled == "on", data)
                except Exception as exc:
                    result = {"model": args.model, "kind": kind, "precision": precision, "compile": compiled == "on",
                              "batch": args.batch, "error": _short(f"{type(exc).__name__}: {exc}")}
                print(json.dumps(result), flush=True)
                results.append(result)
    return results


def main() -> None:
    parser = bench_parser(__doc__)
    parser.add_argument("--model", default="hivt64")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--model-option", action="append", default=[], metavar="KEY=VALUE",
                        help="backbone option, repeatable, JSON values (e.g. lane_spacing_m=5 for HiVT)")
    parser.add_argument("--precision", default="auto", help="auto, fp32, bf16 or fp16 (runtime/precision.py)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the trained module")
    parser.add_argument("--matrix", help="KINDS:PRECISIONS:COMPILE, e.g. supervised,ssl:bf16,fp32:off,on")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--objectives", nargs="+", choices=KINDS, default=None,
                        help="kinds of step to time (default: supervised and ssl, plus mae for a token backbone)")
    parser.add_argument("--profile", action="store_true", help="profile one more step of each kind")
    parser.add_argument("--child", choices=KINDS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.matrix:
        results = run_matrix(args)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(results, indent=2) + "\n")
        return
    if args.child:
        print(json.dumps(run_kind(args.child, args)))
        return
    kinds = args.objectives
    if kinds is None:
        from smartpretrain.train.backbones import build
        from smartpretrain.train.backbones.base import MaskedTokenBackbone

        kinds = ["supervised", "ssl"] + (["mae"] if isinstance(build(args.model), MaskedTokenBackbone) else [])
    if "supervised" not in kinds:
        kinds = ["supervised", *kinds]  # the baseline of every ratio
    results = {}
    for kind in kinds:
        command = [sys.executable, __file__, "--child", kind, "--model", args.model, "--batch", str(args.batch),
                   "--steps", str(args.steps), "--warmup", str(args.warmup), "--device", args.device,
                   "--precision", args.precision] + (["--compile"] if args.compile else [])
        for item in args.model_option:
            command += ["--model-option", item]
        if args.profile:
            command.append("--profile")
        out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
        results[kind] = json.loads(out.strip().splitlines()[-1])
    sup = results["supervised"]
    windows = f", {results['ssl']['agents']} in the anchor windows" if "ssl" in results else ""
    mode = sup["precision"] + (", compiled" if args.compile else "")
    print(f"{args.model} on {args.device} ({mode}), {args.batch} AV2 scenarios "
          f"({sup['agents']} agents downstream{windows}), options {model_options(args.model_option) or 'none'}")
    for kind in kinds:
        r = results[kind]
        print(f"{LABELS[kind]:20s} {r['median_s']:8.3f} s   peak {r['peak_mb']:8.0f} MB")
    for kind in kinds:
        if kind != "supervised":
            r = results[kind]
            target = "   (target <= 1.6x time)" if kind == "ssl" else ""
            print(f"{LABELS[kind] + ' / supervised':34s} {r['median_s'] / sup['median_s']:6.2f}x time  "
                  f"{r['peak_mb'] / sup['peak_mb']:.2f}x memory{target}")
    for kind, result in results.items():
        if "profile" in result:
            prof = result["profile"]
            print(f"{kind} step profiled: {prof['total_ms']:.0f} ms, radius graphs {prof['graph_ms']:.0f} ms "
                  f"({prof['graph_ms'] / prof['total_ms']:.1%}); top operators by self time:")
            for name, ms in prof["top_ops"]:
                print(f"    {name:40s} {ms:8.0f} ms  {ms / prof['total_ms']:6.1%}")


if __name__ == "__main__":
    main()
