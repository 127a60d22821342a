"""A run over two shard sets (generated AV2 + WOMD) logs every loss per source dataset: `tcl/<dataset>`,
`trl/<dataset>`, `loss/<dataset>`, `count/<dataset>` in metrics.csv and the same values in TensorBoard, an empty
cell where a step's batches held no agent of a source, and per row (`--log-every 1`) a count-weighted mean equal
to the logged total; under DDP the ranks' sums and counts are pooled (2 gloo processes)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from smartpretrain.convert.config import ConvertConfig
from smartpretrain.convert.waymo.discover import discover
from smartpretrain.convert.waymo.write import write_sample
from smartpretrain.convert.writer import convert_split
from smartpretrain.train.backbones import register
from smartpretrain.train.runtime.launch import Launch
from smartpretrain.train.runtime.metrics_sink import TENSORBOARD_DIR
from smartpretrain.train.runtime.per_source import COUNT_PREFIX, SUM_PREFIX, SourceTally
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})
DATASETS = ("argoverse2", "waymo")


@pytest.fixture(scope="module")
def womd_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 generated WOMD scenarios converted into shards of 3."""
    root = tmp_path_factory.mktemp("womd-shards")
    write_sample(root / "raw" / "training", 8, seed=12, progress=False)
    items = discover(root / "raw" / "training")["training"]
    convert_split(items, root / "shards", "training", ConvertConfig("waymo", shard_size=3), progress=False)
    return root / "shards"


def test_a_mixed_run_logs_each_loss_per_source_in_metrics_csv_and_tensorboard(run_shards: Path, womd_shards: Path,
                                                                             tmp_path: Path) -> None:
    pytest.importorskip("tensorboard", reason="the tensorboard package is part of the install (pip install -e .)")
    from test_tensorboard import event_scalars

    run = tmp_path / "run"
    config = PretrainConfig(shards=[str(run_shards), str(womd_shards)], out=str(run), model="tiny10", epochs=1,
                            batch_size=3, lr=1e-3, workers=0, checkpoint_every=100, log_every=1, device="cpu",
                            seed=5, shuffle_buffer=8)
    summary = pretrain(config, progress=False, tensorboard=True)
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["steps"] >= 4
    per_source = {f"{term}/{d}" for term in ("loss", "tcl", "trl", "count") for d in DATASETS}
    assert per_source <= set(rows[0])
    present = {d: [r[f"count/{d}"] != "" for r in rows] for d in DATASETS}
    assert all(any(flags) for flags in present.values())  # each source trained on at some step
    for r in rows:
        counts = {d: float(r[f"count/{d}"]) for d in DATASETS if r[f"count/{d}"] != ""}
        assert counts and sum(counts.values()) == float(r["num_agents"])
        for d in DATASETS:  # an absent source has no value at all, not a 0
            assert (r[f"tcl/{d}"] == "") == (d not in counts) and (r[f"trl/{d}"] == "") == (d not in counts)
        for term in ("loss", "tcl", "trl"):
            weighted = sum(n * float(r[f"{term}/{d}"]) for d, n in counts.items()) / sum(counts.values())
            assert weighted == pytest.approx(float(r[term]), rel=1e-5, abs=1e-5), (r["step"], term)
    scalars = event_scalars(run / TENSORBOARD_DIR)
    for name in per_source:
        column = {int(r["step"]): float(r[name]) for r in rows if r[name] != ""}
        assert scalars[name].keys() == column.keys(), name
        for step, value in column.items():
            assert scalars[name][step] == pytest.approx(value, rel=1e-6, abs=1e-9), (name, step)


def _tally_rank(rank: int, world: int, root: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{root}/store", rank=rank, world_size=world)
    try:
        tally = SourceTally(("a", "b", "c"))  # "b" only on rank 0, "c" on no rank
        sums = {0: [1.0, 6.0, 0.0], 1: [9.0, 0.0, 0.0]}[rank]
        counts = {0: [1.0, 2.0, 0.0], 1: [3.0, 0.0, 0.0]}[rank]
        tally.add({SUM_PREFIX + "tcl": torch.tensor(sums), COUNT_PREFIX + "tcl": torch.tensor(counts),
                   SUM_PREFIX + "loss": torch.tensor(sums), COUNT_PREFIX + "loss": torch.tensor(counts)})
        torch.save(tally.row(Launch(torch.device("cpu"), rank, world)), f"{root}/row{rank}.pt")
        dist.barrier()
    finally:
        dist.destroy_process_group()
    os._exit(0)  # results are on disk (see test_ssl's DDP worker)


def test_under_ddp_every_rank_logs_the_sources_pooled_over_ranks_by_count(tmp_path: Path) -> None:
    mp.spawn(_tally_rank, args=(2, str(tmp_path)), nprocs=2, join=True)
    rows = [torch.load(tmp_path / f"row{r}.pt") for r in range(2)]
    assert rows[0] == rows[1]
    assert rows[0] == {"loss/a": 10.0 / 4, "tcl/a": 10.0 / 4, "count/a": 4.0,
                       "loss/b": 3.0, "tcl/b": 3.0, "count/b": 2.0}
