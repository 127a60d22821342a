"""The training loader per device: pinned memory on CUDA (through the numpy hand-off), non_blocking copies,
persistent workers that follow the epochs and a resume, and a prefetch sized from the batch."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from smartpretrain.train.backbones import build
from smartpretrain.train.data import loader as loader_module
from smartpretrain.train.data.loader import (
    MAX_PREFETCH_FACTOR,
    PREFETCH_SCENARIOS,
    BatchLoader,
    loader_settings,
    pack_batch,
    prefetch_factor,
)
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.runtime import trainer
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from torch.overrides import TorchFunctionMode


def test_settings_per_device() -> None:
    cpu, gpu = torch.device("cpu"), torch.device("cuda", 0)
    assert loader_settings(cpu, 32, 0) == {"pin_memory": False}
    assert loader_settings(gpu, 32, 0) == {"pin_memory": True}  # no workers: no worker options
    assert loader_settings(cpu, 32, 4) == {"pin_memory": False, "persistent_workers": True, "prefetch_factor": 2}
    assert loader_settings(gpu, 32, 8) == {"pin_memory": True, "persistent_workers": True, "prefetch_factor": 2}
    # small batches keep more of them ready: PREFETCH_SCENARIOS over all workers, within [2, MAX_PREFETCH_FACTOR]
    assert prefetch_factor(4, 4) == min(MAX_PREFETCH_FACTOR, PREFETCH_SCENARIOS // 16)
    assert prefetch_factor(16, 2) == PREFETCH_SCENARIOS // 32
    assert prefetch_factor(1, 1) == MAX_PREFETCH_FACTOR and prefetch_factor(512, 16) == 2


def test_the_run_builds_its_loader_with_the_device_settings(run_shards: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    built: list[dict] = []

    class Recording(BatchLoader):
        def __init__(self, *args, **kwargs) -> None:
            built.append(kwargs)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(trainer, "BatchLoader", Recording)  # what the Trainer builds its loader with
    config = PretrainConfig(shards=[str(run_shards)], out=str(tmp_path / "run"), model="hivt",
                            model_options={"embed_dim": 16, "num_heads": 2, "num_temporal_layers": 1,
                                           "num_global_layers": 1, "local_radius": 20.0, "lane_spacing_m": 10.0},
                            epochs=1, max_steps=1, batch_size=2, lr=1e-3, workers=2, device="cpu", seed=1)
    pretrain(config, progress=False)
    (kwargs,) = built
    assert kwargs["pin_memory"] is False and kwargs["persistent_workers"] is True
    assert kwargs["prefetch_factor"] == prefetch_factor(2, 2) and kwargs["num_workers"] == 2


def _ids(batches) -> list[list[str]]:
    return [list(batch) for batch in batches]


def test_persistent_workers_follow_the_epoch_and_a_resume(run_shards: Path) -> None:
    """Each epoch (and a restored mid-epoch position) through 2 persistent workers gives the in-process order.
    Without the shared position the workers would replay the epoch they started with."""
    def ids(items: list) -> list[str]:
        return [s.scenario_id for s in items]

    reference = ShardStream([str(run_shards)], seed=4, batch_size=2)
    expected = {}
    for epoch in (0, 1, 2):
        reference.set_epoch(epoch)
        expected[epoch] = [ids(b) for b in BatchLoader(reference, batch_size=2, collate_fn=list)]
    stream = ShardStream([str(run_shards)], seed=4, batch_size=2)
    stream.share_position()
    workers = BatchLoader(stream, batch_size=2, collate_fn=list, num_workers=2, persistent_workers=True)
    for epoch in (0, 1, 2):
        stream.set_epoch(epoch)
        assert [ids(b) for b in workers] == expected[epoch], epoch
    assert expected[1] != expected[0]
    stream.load_state_dict({**stream.state_dict(taken=0), "epoch": 1, "consumed": 4})
    assert [ids(b) for b in workers] == expected[1][2:]


def test_pinning_goes_through_the_numpy_hand_off(monkeypatch: pytest.MonkeyPatch) -> None:
    """With pin_memory, DataLoader's pin step gets the hand-off object, which unpacks and pins every tensor (the
    CPU has no pinned memory: `Tensor.pin_memory` is replaced by a recording copy)."""
    pinned: set[int] = set()

    def fake_pin(self: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        copy = self.clone()
        pinned.add(id(copy))
        return copy

    monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    monkeypatch.setattr(torch.accelerator, "is_available", lambda: True)

    def collate(items: list[int]) -> dict:
        values = torch.tensor(items, dtype=torch.float32)
        return {"x": values, "nested": [values.long(), {"mask": values > 1}], "name": "batch"}

    handoff = loader_module._Handoff(pack_batch(collate([1, 2])), packed=True)
    out = handoff.pin_memory().open()
    assert torch.equal(out["x"], torch.tensor([1.0, 2.0])) and id(out["x"]) in pinned
    assert id(out["nested"][0]) in pinned and id(out["nested"][1]["mask"]) in pinned and out["name"] == "batch"
    batches = list(BatchLoader(list(range(4)), batch_size=2, collate_fn=collate, pin_memory=True))
    assert len(batches) == 2 and all(id(b["x"]) in pinned for b in batches)


def test_batches_move_with_non_blocking_copies(run_shards: Path) -> None:
    class Copies(TorchFunctionMode):
        def __init__(self) -> None:
            super().__init__()
            self.flags: list[bool] = []

        def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[override]
            kwargs = kwargs or {}
            if getattr(func, "__name__", "") == "to":
                self.flags.append(bool(kwargs.get("non_blocking", False)))
            return func(*args, **kwargs)

    from smartpretrain.train.data.pair_batch import collate_pair_batch
    from smartpretrain.train.data.pairs import WindowPairs

    backbone = build("hivt", embed_dim=16, num_heads=2, num_temporal_layers=1, num_global_layers=1)
    pairs = list(WindowPairs(ShardStream([str(run_shards)], shuffle_buffer=1), 20, seed=0))[:2]
    batch = collate_pair_batch(backbone, pairs)
    with Copies() as copies:
        batch.to(torch.device("cpu"), backbone)
    assert len(copies.flags) > 20 and all(copies.flags)
