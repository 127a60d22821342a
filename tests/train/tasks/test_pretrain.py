"""The pre-training loop, run folder, exact resume, encoder export and a 2-process DDP run, on real shards converted
from generated AV2 data, with the small test backbone (tests/train/tiny_backbone.py) registered as "tiny"."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from smartpretrain.convert.argoverse2.discover import discover
from smartpretrain.convert.argoverse2.write import write_sample
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.runtime.run_folder import load_checkpoint
from smartpretrain.train.tasks.export import load_encoder, read_encoder
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> str:
    root = tmp_path_factory.mktemp("pretrain")
    write_sample(root / "raw" / "train", 10, seed=3, progress=False)
    items = discover(root / "raw" / "train")["train"]
    convert_split(items, root / "shards", "train", ConvertConfig("argoverse2", shard_size=3, track_filter="all"),
                  progress=False)
    return str(root / "shards")


def config(shards: str, out: Path, **changes: object) -> PretrainConfig:
    base = dict(shards=[shards], out=str(out), model="tiny10", epochs=2, batch_size=4, lr=1e-3, workers=0,
                checkpoint_every=3, log_every=1, device="cpu", seed=5)
    base.update(changes)
    return PretrainConfig(**base)  # type: ignore[arg-type]


def model_state(run: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(run)["model"]


def test_run_folder_metrics_and_schedules(shards: str, tmp_path: Path) -> None:
    summary = pretrain(config(shards, tmp_path / "run"), progress=False)
    run = tmp_path / "run"
    # 10 scenarios, batch 4 -> 3 steps per epoch, 2 epochs
    assert summary["steps"] == summary["total_steps"] == 6 and summary["finished"]
    assert summary["scenarios"] == 20
    stored = json.loads((run / "config.json").read_text())
    assert stored["model"] == "tiny10" and stored["total_steps"] == 6 and stored["history_steps"] == 10
    env = json.loads((run / "environment.json").read_text())
    assert env["torch"] == torch.__version__
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    momentum = [float(r["momentum"]) for r in rows]
    assert momentum == sorted(momentum) and momentum[-1] == pytest.approx(1.0) and momentum[0] > 0.996
    lrs = [float(r["lr"]) for r in rows]
    assert max(lrs) == pytest.approx(1e-3, rel=1e-6) and lrs[-1] < lrs[1]  # warm-up then cosine decay
    for r in rows:
        assert float(r["loss"]) == pytest.approx(float(r["tcl"]) + float(r["trl"]), rel=1e-4)
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["last.pt", "step-000003.pt", "step-000006.pt"]
    state = torch.load(run / "checkpoints" / "last.pt", weights_only=True)  # plain state dicts only
    assert state["step"] == 6 and state["stream"]["epoch"] == 1


def test_resume_continues_exactly_with_workers(shards: str, tmp_path: Path) -> None:
    straight = tmp_path / "straight"
    pretrain(config(shards, straight), progress=False)
    # stop mid-epoch (step 2 of epoch 0, 8 of 10 scenarios consumed), continue with DataLoader workers
    split = tmp_path / "split"
    first = pretrain(config(shards, split), stop_after_steps=2, progress=False)
    assert first["steps"] == 2 and not first["finished"]
    assert load_checkpoint(split)["stream"] == {
        "epoch": 0, "consumed": 8, "seed": 5, "world_size": 1, "rank": 0, "done": []
    }
    resumed = dict(config(shards, split).__dict__, workers=2)
    second = pretrain(PretrainConfig(**resumed), resume=split, progress=False)
    assert second["steps"] == 6 and second["finished"]
    a, b = model_state(straight), model_state(split)
    assert a.keys() == b.keys()
    for name in a:
        assert torch.allclose(a[name], b[name], atol=1e-6), name
    with (split / "metrics.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [1, 2, 3, 4, 5, 6]


def test_cli_pretrain_then_export_encoder(shards: str, tmp_path: Path) -> None:
    runner = CliRunner(env={"COLUMNS": "400"})  # rich wraps error boxes at the terminal width: long tmp paths
    run = tmp_path / "cli-run"
    result = runner.invoke(app, ["pretrain", "--shards", shards, "--out", str(run), "--model", "tiny10",
                                 "--max-steps", "2", "--batch-size", "4", "--workers", "0", "--device", "cpu",
                                 "--no-progress", "--no-tcl"])
    assert result.exit_code == 0, result.output
    assert json.loads((run / "config.json").read_text())["tcl"] is False
    again = runner.invoke(app, ["pretrain", "--shards", shards, "--out", str(run), "--model", "tiny10"])
    assert again.exit_code != 0 and "already holds a run" in again.output
    checkpoint = load_checkpoint(run)["model"]
    # 2 EMA steps of 0.996 -> 1: the momentum encoder still holds m(1)·m(2) of its random init, so "auto" (the
    # default) exports the online encoder; --branch momentum still gives the momentum one, with a warning
    m = [1 - (1 - 0.996) * (math.cos(math.pi * k / 2) + 1) / 2 for k in (1, 2)]
    momentum_out = tmp_path / "momentum.pt"
    result = runner.invoke(app, ["export-encoder", str(run), "--out", str(momentum_out), "--branch", "momentum"])
    assert result.exit_code == 0 and "mostly random" in result.output
    momentum_payload = read_encoder(momentum_out)
    assert momentum_payload["ema_init_weight"] == pytest.approx(m[0] * m[1], rel=1e-12)
    for key, value in momentum_payload["state_dict"].items():
        assert torch.equal(value, checkpoint[f"momentum_backbone.{key}"]), key
    out = tmp_path / "encoder.pt"
    result = runner.invoke(app, ["export-encoder", str(run), "--out", str(out)])
    assert result.exit_code == 0, result.output
    payload = read_encoder(out)
    assert payload["model"] == "tiny10" and payload["branch"] == "online"
    for key, value in payload["state_dict"].items():
        assert torch.equal(value, checkpoint[f"backbone.{key}"]), key
    fresh = TinyBackbone(history_steps=10, embed_dim=16)
    report = load_encoder(fresh, out)
    assert report.loaded == sorted(payload["state_dict"]) and report.unexpected == []
    assert report.missing == ["decoder.bias", "decoder.weight"]  # trained fresh in fine-tuning
    assert torch.equal(fresh.encoder[0].weight, payload["state_dict"]["encoder.0.weight"])
    wrong = TinyBackbone(history_steps=12, embed_dim=16)
    with pytest.raises(ValueError, match="does not fit"):
        load_encoder(wrong, out)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_rank(rank: int, world: int, port: int, shards: str, out: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})
    summary = pretrain(config(shards, Path(out), epochs=1, batch_size=2), progress=False)
    Path(out, f"rank{rank}.json").write_text(json.dumps(summary))


def single_process_reference(shards: str, cfg: PretrainConfig, world: int) -> tuple[list[float], dict]:
    """What the design says a `world`-rank run computes: one process, the same initial weights (the same seed, the
    same construction order as pretrain()), each step on the global batch = every rank's chunk of that step in rank
    order. Returns the loss of each step and the final weights."""
    from smartpretrain.train.data.pair_batch import collate_pair_batch
    from smartpretrain.train.data.pairs import WindowPairs
    from smartpretrain.train.data.stream import ShardStream
    from smartpretrain.train.runtime.optim import build_optimizer

    cfg = cfg.with_recipe()
    torch.manual_seed(cfg.seed)
    backbone = cfg.backbone()
    model = cfg.trained_module(backbone)
    chunks = []
    for rank in range(world):
        stream = ShardStream([shards], seed=cfg.seed, shuffle_buffer=cfg.shuffle_buffer, rank=rank, world_size=world,
                             batch_size=cfg.batch_size)
        pairs = list(WindowPairs(stream, backbone.history_steps, seed=cfg.seed))
        chunks.append([pairs[i:i + cfg.batch_size] for i in range(0, len(pairs), cfg.batch_size)])
    total = len(chunks[0])
    optimizer, scheduler, decay = build_optimizer([model], lr=cfg.lr, weight_decay=cfg.weight_decay,
                                                  total_steps=total, warmup_steps=max(1, total // 20))
    model.train()
    losses = []
    for step in range(total):
        out = model(collate_pair_batch(backbone, [pair for rank in chunks for pair in rank[step]]))
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        decay.apply(step)
        optimizer.step()
        scheduler.step()
        model.update_momentum(step + 1, total)
        losses.append(float(out["loss"].detach()))
    return losses, model.state_dict()


def test_ddp_two_processes_agree_and_finish(shards: str, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    mp.spawn(_ddp_rank, args=(2, _free_port(), shards, str(out)), nprocs=2, join=True)
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]
    # 10 scenarios over 2 ranks: 5 each, batch 2 -> 3 steps on both ranks
    assert [r["steps"] for r in ranks] == [3, 3] and [r["scenarios"] for r in ranks] == [5, 5]
    assert ranks[0]["world_size"] == 2
    assert load_checkpoint(out)["step"] == 3
    # the values: the logged (global) losses and the final weights are those of one process on the global batches
    losses, weights = single_process_reference(shards, config(shards, out, epochs=1, batch_size=2), world=2)
    with (out / "metrics.csv").open() as f:
        logged = [float(r["loss"]) for r in csv.DictReader(f)]
    assert logged == [pytest.approx(v, rel=1e-5) for v in losses]
    saved = load_checkpoint(out)["model"]
    # Not compared: the biases whose output only shifts the input of a BatchNorm (projector.0/3, predictor.0): their
    # exact gradient is zero, so AdamW turns float noise into lr-sized steps; and the running means they shift.
    no_gradient = re.compile(r"(projector\.[03]|predictor\.0)\.bias$|running_mean$")
    compared = [name for name in weights if not no_gradient.search(name)]
    assert len(compared) > 0.8 * len(weights)
    for name in compared:
        torch.testing.assert_close(saved[name], weights[name], rtol=1e-4, atol=5e-5, msg=name)


def test_show_reconstruction_png(shards: str, tmp_path: Path) -> None:
    from smartpretrain.schema.shards import iter_scenarios

    run = tmp_path / "run"
    pretrain(config(shards, run, epochs=1), progress=False)
    scenario_id = next(iter(iter_scenarios(Path(shards)))).scenario.scenario_id
    out = tmp_path / "recon.png"
    result = CliRunner().invoke(app, ["show-reconstruction", str(run), "--scenario", scenario_id, "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert "mean reconstruction error" in result.output
    missing = CliRunner().invoke(app, ["show-reconstruction", str(run), "--scenario", "nope", "--out", str(out)])
    assert missing.exit_code != 0 and "is not in" in str(missing.exception)


def _ddp_rank_uneven(rank: int, world: int, port: int, sources: list[str], out: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})
    summary = pretrain(PretrainConfig(shards=sources, out=out, model="tiny10", history_steps=30, epochs=1,
                                      batch_size=1, workers=0, device="cpu", seed=1, skip_corrupt=True,
                                      checkpoint_every=100), progress=False)
    Path(out, f"rank{rank}.json").write_text(json.dumps(summary))


def test_ddp_ranks_with_skipped_batches_and_a_corrupt_shard_stay_in_step(shards: str, tmp_path: Path) -> None:
    """AV2 test-split scenarios (50 steps) cannot hold two 30-step windows, so some batches of one rank have nothing
    to train on; a corrupt shard (skipped) makes the ranks' epochs uneven. Both ranks must still finish (every
    collective paired), with the same number of steps, the whole schedule."""
    import shutil

    corrupt = tmp_path / "shards"
    shutil.copytree(shards, corrupt)
    manifest = next(corrupt.rglob("manifest.json"))
    shard = manifest.parent / json.loads(manifest.read_text())["shards"][0]["path"]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # sha256 mismatch: the shard's 3 scenarios are skipped on whichever rank
    shard.write_bytes(bytes(data))
    write_sample(tmp_path / "raw" / "test", 6, seed=40, split="test", progress=False)
    items = discover(tmp_path / "raw" / "test")["test"]
    convert_split(items, tmp_path / "test-shards", "test", ConvertConfig("argoverse2", shard_size=3,
                                                                         track_filter="all"), progress=False)
    out = tmp_path / "ddp"
    context = mp.start_processes(_ddp_rank_uneven, args=(2, _free_port(), [str(corrupt), str(tmp_path / "test-shards")],
                                                         str(out)), nprocs=2, join=False, start_method="spawn")
    deadline_s = 180
    for _ in range(deadline_s):
        if context.join(timeout=1):
            break
    else:
        for process in context.processes:
            process.kill()
        pytest.fail(f"DDP ranks did not finish within {deadline_s} s (a collective hung)")
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]
    assert ranks[0]["steps"] == ranks[1]["steps"] == ranks[0]["total_steps"]
    assert sum(r["skipped"].get("too short for two windows", 0) for r in ranks) > 0
    # the ranks skipped their pair-less batches together, so they consumed the same number of batches (batch 1,
    # a skipped corrupt sample counted as a position); the checkpoint stores each rank's own (test_resume.py)
    assert ranks[0]["scenarios"] == ranks[1]["scenarios"]
