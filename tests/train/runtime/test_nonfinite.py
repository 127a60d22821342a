"""A step whose loss or gradients are not finite: `--on-nonfinite stop` (the default) ends the run with one line
naming the step and its batch's scenarios, before any checkpoint after it; `skip` leaves weights and optimizer state
exactly as they were before that step (bit for bit, against the checkpoint of the step before), counts and names
the step, and goes on to finite weights. The scenario is made non-finite through a backbone whose features are NaN
for one named scenario (a real shard's values are bounded by `validate`, so the loss cannot overflow from them)."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest
import torch
from smartpretrain.schema import Scenario
from smartpretrain.train.backbones import register
from smartpretrain.train.cli import app
from smartpretrain.train.data.stream import ShardStream
from smartpretrain.train.runtime.launch import Launch
from smartpretrain.train.runtime.nonfinite import NONFINITE_GRADIENT, NONFINITE_LOSS, NonFiniteGuard
from smartpretrain.train.runtime.precision import Precision
from smartpretrain.train.runtime.run_folder import read_checkpoint
from smartpretrain.train.tasks.finetune import FinetuneConfig, finetune
from smartpretrain.train.tasks.pretrain import PretrainConfig, pretrain
from tiny_backbone import TinyBackbone
from typer.testing import CliRunner, Result

CPU = torch.device("cpu")


class PoisonedTiny(TinyBackbone):
    """TinyBackbone whose features are NaN for the scenarios named in `poison` (so is their loss)."""

    def __init__(self, *args: Any, poison: Iterable[str] = (), **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.poison = frozenset(poison)

    def featurize(self, scenario: Scenario) -> dict[str, Any]:
        out = super().featurize(scenario)
        if scenario.scenario_id in self.poison:
            out["features"] = torch.full_like(out["features"], float("nan"))
        return out


register("poisoned", PoisonedTiny, {"poisoned10": {"history_steps": 10, "embed_dim": 16}})


def sp_train(*args: str | Path) -> Result:
    return CliRunner(env={"COLUMNS": "400"}).invoke(app, [str(a) for a in args])


def epoch_order(shards: Path, seed: int = 5) -> list[str]:
    """Scenario ids in the order a one-process run (batch 2, default shuffle buffer) reads them in epoch 0."""
    stream = ShardStream([str(shards)], seed=seed, batch_size=2)
    return [stream.key(int(s), int(m)).rsplit("/", 1)[-1] for s, m in zip(*stream.positions())]


def finetune_args(shards: Path, out: Path, poisoned: str, *more: str) -> list[str | Path]:
    return ["finetune", "--shards", shards, "--out", out, "--model", "poisoned10", "--model-option",
            f"poison={json.dumps([poisoned])}", "--batch-size", "2", "--max-steps", "5", "--workers", "0",
            "--device", "cpu", "--seed", "5", "--lr", "1e-2", "--no-progress", "--no-tensorboard", *more]


def test_stop_names_the_step_and_its_scenarios_and_saves_nothing_after_it(run_shards: Path, tmp_path: Path) -> None:
    order = epoch_order(run_shards)
    poisoned = order[4]  # batch 3 of epoch 0: step 3
    run = tmp_path / "run"
    # rows only at step 5 and checkpoints every 2 steps: the step is named from the device codes, not the read
    result = sp_train(*finetune_args(run_shards, run, poisoned, "--log-every", "5", "--checkpoint-every", "2"))
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = result.stderr.strip().splitlines()[-1:]
    assert line.startswith("error: step 3: non-finite loss on scenarios ") and poisoned in line, line
    assert order[5] in line  # the batch's other scenario is named too
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["last.pt", "step-000002.pt"]
    assert read_checkpoint(run / "checkpoints" / "last.pt")["step"] == 2
    assert not (run / "metrics.csv").exists()  # the first row (step 5) would come after the bad step


def test_skip_leaves_weights_and_optimizer_state_as_before_the_step_and_goes_on(
        run_shards: Path, tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    order = epoch_order(run_shards)
    poisoned = order[4]
    run = tmp_path / "run"
    config = FinetuneConfig(shards=[str(run_shards)], out=str(run), model="poisoned10",
                            model_options={"poison": [poisoned]}, batch_size=2, max_steps=5, workers=0, device="cpu",
                            seed=5, lr=1e-2, log_every=1, checkpoint_every=1, on_nonfinite="skip")
    finetune(config, stop_after_steps=4, progress=False)  # a resume in between: the counts travel in checkpoints
    warned = capfd.readouterr().err
    assert "warning: step 3: non-finite loss on scenarios" in warned and poisoned in warned
    resumed = sp_train("finetune", "--resume", run, "--no-progress", "--no-tensorboard")
    assert resumed.exit_code == 0, resumed.output
    summary = json.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["steps"] == 5
    assert summary["skipped_steps"] == {"non-finite loss": 1}
    ((step, reason, ids),) = summary["skipped_step_records"]
    assert (step, reason) == (3, "non-finite loss") and set(ids) == {order[4], order[5]}

    before, at = (read_checkpoint(run / "checkpoints" / f"step-00000{k}.pt") for k in (2, 3))
    for name, value in before["model"].items():
        assert torch.equal(value, at["model"][name]), name  # no weight changed on the skipped step
    states = before["optimizer"]["state"], at["optimizer"]["state"]
    assert states[0].keys() == states[1].keys()
    for index, state in states[0].items():
        for key, value in state.items():
            assert torch.equal(value, states[1][index][key]), (index, key)  # moments and AdamW's step count too
    after = read_checkpoint(run / "checkpoints" / "step-000004.pt")
    assert any(not torch.equal(v, after["model"][k]) for k, v in at["model"].items())  # training went on
    final = read_checkpoint(run / "checkpoints" / "last.pt")["model"]
    assert all(bool(torch.isfinite(v).all()) for v in final.values())

    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["skipped_steps"] for r in rows] == ["", "", "1", "1", "1"]
    assert math.isnan(float(rows[2]["loss"])) and all(math.isfinite(float(r["loss"])) for r in rows if r is not rows[2])


def test_skip_in_pretraining_keeps_every_tensor_finite(run_shards: Path, tmp_path: Path) -> None:
    """Window pairs (SmartPretrain: online + momentum branch, their EMA) with one scenario's windows NaN."""
    order = epoch_order(run_shards)
    config = PretrainConfig(shards=[str(run_shards)], out=str(tmp_path / "run"), model="poisoned10",
                            model_options={"poison": [order[0]]}, epochs=2, batch_size=2, lr=1e-2, workers=0,
                            log_every=2, device="cpu", seed=5, on_nonfinite="skip")
    summary = pretrain(config, progress=False)
    assert summary["finished"] and summary["skipped_steps"] == {"non-finite loss": 2}  # once per epoch
    assert [r[0] for r in summary["skipped_step_records"]][0] == 1 and all(order[0] in r[2]
                                                                           for r in summary["skipped_step_records"])
    state = read_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert all(bool(torch.isfinite(v).all()) for v in state["model"].values() if v.is_floating_point())
    assert math.isfinite(summary["final"]["loss"])


class Linear(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.layer = torch.nn.Linear(4, 3)
        self.norm = torch.nn.BatchNorm1d(3)  # buffers the forward pass changes

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.layer(x))


def guarded_steps(fused: bool, inputs: list[torch.Tensor], guard: bool = True,
                  ) -> tuple[Linear, torch.optim.Optimizer, list[int]]:
    model = Linear()
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.1, weight_decay=0.1, fused=fused or None)
    precision = Precision("fp32", CPU)
    keeper = NonFiniteGuard(model, precision, Launch(CPU, 0, 1), "skip") if guard else None
    codes = []
    for x in inputs:
        if keeper is not None:
            keeper.before_forward()
        loss = model(x).pow(2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if keeper is None:
            precision.step(optimizer)
            continue
        found = keeper.check(loss, optimizer)
        keeper.optimizer_step(optimizer, found)
        codes.append(int(found[0]))
    return model, optimizer, codes


def snapshot(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    out = {f"model.{k}": v.clone() for k, v in model.state_dict().items()}
    for index, state in optimizer.state_dict()["state"].items():
        out.update({f"opt.{index}.{k}": v.clone() for k, v in state.items()})
    return out


@pytest.mark.parametrize("fused", [False, True], ids=["foreach+where", "fused-found_inf"])
def test_both_skip_mechanisms_change_nothing_on_a_bad_step_and_are_exact_otherwise(fused: bool) -> None:
    """The CPU's foreach AdamW (copies put back with torch.where) and a fused AdamW (its found_inf, as on CUDA):
    a NaN batch changes no parameter, moment, step count or BatchNorm statistic, even as the very first step; the
    finite steps are bit for bit those of the same optimizer without the guard."""
    g = torch.Generator().manual_seed(1)
    good = [torch.randn(8, 4, generator=g) for _ in range(3)]
    bad = torch.full((8, 4), float("nan"))
    model, optimizer, codes = guarded_steps(fused, [bad, good[0], good[1], bad, good[2]])
    assert codes == [NONFINITE_LOSS, 0, 0, NONFINITE_LOSS, 0]
    plain_model, plain_optimizer, _ = guarded_steps(fused, good, guard=False)
    ours, theirs = snapshot(model, optimizer), snapshot(plain_model, plain_optimizer)
    assert ours.keys() == theirs.keys()
    for name in ours:
        assert torch.equal(ours[name], theirs[name]), name


def test_a_finite_loss_with_a_non_finite_gradient_is_caught() -> None:
    weight = torch.nn.Parameter(torch.zeros(2))
    module = torch.nn.Module()
    module.weight = weight
    optimizer = torch.optim.AdamW([weight], lr=0.1)
    keeper = NonFiniteGuard(module, Precision("fp32", CPU), Launch(CPU, 0, 1), "skip")
    keeper.before_forward()
    loss = torch.sqrt(weight.abs()).sum()  # 0 at 0, its gradient inf
    loss.backward()
    found = keeper.check(loss, optimizer)
    keeper.optimizer_step(optimizer, found)
    assert int(found[0]) == NONFINITE_GRADIENT and torch.equal(weight.detach(), torch.zeros(2))
