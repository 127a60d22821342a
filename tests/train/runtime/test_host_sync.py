"""No host synchronisation inside a training step except the logged scalars every --log-every steps.

On a GPU a host read of a device value (`.item()`, `float(t)`, `bool(t)`, `.tolist()`, `.cpu()`, `.numpy()`, a
`nonzero`, a boolean-mask selection, `bincount`, `unique`, ...) waits until the device has finished everything
queued before it. The CPU has no such wait, so it is emulated: a TorchFunctionMode sees every such call during a
real training run and attributes it to the innermost function of this package (tests count theirs out). Not
counted: `.to(device)`, which on a CPU run cannot be told from a copy back to the host. Calls made
while the DataLoader builds a batch (the data side, CPU by design) are not in the step; calls made by the
optimizer's own code are torch's (on CUDA the loop uses fused AdamW, whose step counters live on the device).

What remains inside a backbone is listed, not hidden: HiVT reads one edge count (`nonzero`) per radius graph.
"""

from __future__ import annotations

import csv
import sys
from collections import Counter
from pathlib import Path
from types import FrameType

import pytest
import torch
from smartpretrain.train.backbones import register
from smartpretrain.train.runtime import trainer
from smartpretrain.train.ssl.variant import ssl_variant
from smartpretrain.train.tasks.finetune import FinetuneConfig, finetune
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone
from torch.overrides import TorchFunctionMode

register("tiny", TinyBackbone, {"tiny10": {"history_steps": 10, "embed_dim": 16}})

PACKAGE = Path(trainer.__file__).parents[1]  # .../train
TINY_HIVT = {"embed_dim": 16, "num_heads": 2, "num_temporal_layers": 1, "num_global_layers": 1,
             "local_radius": 20.0, "lane_spacing_m": 10.0, "dropout": 0.1}
ALWAYS = {"item", "tolist", "cpu", "numpy", "__bool__", "__float__", "__int__", "__index__", "nonzero",
          "argwhere", "masked_select", "unique", "unique_consecutive", "bincount"}


def _is_sync(func: object, args: tuple, kwargs: dict) -> bool:
    name = getattr(func, "__name__", "")
    if name in ALWAYS:
        return True
    if name in ("__getitem__", "__setitem__", "index_put", "index_put_"):  # a boolean mask sizes from the values
        index = args[1] if len(args) > 1 else None
        items = index if isinstance(index, (tuple, list)) else (index,)
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)
    if name == "repeat_interleave":  # tensor repeats without output_size
        repeats = args[1] if len(args) > 1 else kwargs.get("repeats")
        return isinstance(repeats, torch.Tensor) and kwargs.get("output_size") is None
    return False


class SyncCounter(TorchFunctionMode):
    """Records (site, function) of every host-reading call of this package's code during a run."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: Counter = Counter()
        self.steps = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[override]
        kwargs = kwargs or {}
        if _is_sync(func, args, kwargs):
            site = self._site(sys._getframe(1))
            if site is not None:
                self.calls[(site, getattr(func, "__name__", str(func)))] += 1
        return func(*args, **kwargs)

    @staticmethod
    def _site(frame: FrameType | None) -> str | None:
        """`file:function` of the innermost frame of the package, or None for the data side and the optimizer."""
        inner = None
        while frame is not None:
            filename = frame.f_code.co_filename
            if "torch/utils/data" in filename or "torch/optim" in filename:
                return None  # building a batch (the DataLoader fetch), or torch's optimizer (module doc)
            path = Path(filename)
            comprehension = frame.f_code.co_name in ("<listcomp>", "<dictcomp>", "<setcomp>", "<genexpr>")
            if inner is None and not comprehension and PACKAGE in path.parents:
                inner = f"{path.relative_to(PACKAGE)}:{frame.f_code.co_name}"
            frame = frame.f_back
        return inner


def count_syncs(run: callable) -> tuple[Counter, int]:
    """Syncs of the training steps of `run()` (model building and checkpointing included; both are rare)."""
    counter = SyncCounter()
    original = trainer.train_step  # what the Trainer calls for each optimizer step

    def counted(*args, **kwargs):
        counter.steps += 1
        return original(*args, **kwargs)

    trainer.train_step = counted
    try:
        with counter:
            run()
    finally:
        trainer.train_step = original
    return counter.calls, counter.steps


# the reads of a metrics row: the losses, the per-source sums, the non-finite codes of the steps since the last row
LOGGING = ("runtime/step.py:logged_scalars", "runtime/per_source.py:row", "runtime/nonfinite.py:read")


def _own(calls: Counter) -> Counter:
    """Calls outside the backbones and outside the logging of a metrics row."""
    return Counter({k: v for k, v in calls.items()
                    if not k[0].startswith("backbones/") and not k[0].startswith(LOGGING)})


def test_tiny_pretraining_steps_read_nothing_back_but_the_logged_scalars(run_shards: Path, tmp_path: Path) -> None:
    config = PretrainConfig(shards=[str(run_shards)], out=str(tmp_path / "run"), model="tiny10", epochs=1,
                            batch_size=2, lr=1e-3, workers=0, checkpoint_every=100, log_every=2, device="cpu",
                            seed=5)
    calls, steps = count_syncs(lambda: pretrain(config, progress=False))
    assert steps == 5
    assert not _own(calls), f"host reads in the step: {dict(_own(calls))}"
    assert not any(site.startswith("backbones/") for site, _ in calls)  # the tiny backbone reads nothing back
    logged = sum(v for (site, _), v in calls.items() if site.endswith("logged_scalars"))
    with (tmp_path / "run" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [2, 4, 5]
    assert logged == 4 * len(rows)  # loss, tcl, trl, num_agents per row: only on the logging steps
    per_source = sum(v for (site, _), v in calls.items() if site.endswith("per_source.py:row"))
    assert per_source == len(rows)  # every source's sums and counts in one read per row
    nonfinite = sum(v for (site, _), v in calls.items() if site.endswith("nonfinite.py:read"))
    assert nonfinite == len(rows)  # the steps' non-finite codes: one read per row (the steps only keep them)


@pytest.mark.parametrize("command", ["pretrain", "finetune"])
def test_hivt_steps_read_back_one_edge_count_per_radius_graph(command: str, run_shards: Path,
                                                               tmp_path: Path) -> None:
    common = dict(shards=[str(run_shards)], out=str(tmp_path / command), model="hivt", model_options=TINY_HIVT,
                  epochs=1, max_steps=3, batch_size=2, lr=1e-3, workers=0, checkpoint_every=100, log_every=10,
                  device="cpu", seed=3)
    if command == "pretrain":
        config = PretrainConfig(**common)
        calls, steps = count_syncs(lambda: pretrain(config, progress=False))
        # online encoder on window t, momentum encoder on window t' (and on window t for the released variant's
        # intra-window negatives)
        encodes = 3 if ssl_variant(config.objective_settings()["ssl_variant"]).intra_negatives == "momentum" else 2
    else:
        calls, steps = count_syncs(lambda: finetune(FinetuneConfig(**common), progress=False))
        encodes = 1
    assert steps == 3
    assert not _own(calls), f"host reads in the step: {dict(_own(calls))}"
    backbone = {k: v for k, v in calls.items() if k[0].startswith("backbones/")}
    # agent-agent, agent-lane and the global graph: three radius queries per encode, one nonzero each
    assert backbone == {("backbones/layers/graph.py:radius", "nonzero"): 3 * encodes * steps}, backbone
