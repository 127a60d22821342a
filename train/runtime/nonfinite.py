"""Steps whose loss or gradients are not finite (NaN, inf): found and skipped on the device, reported on the host.

Why not simply read `torch.isfinite(loss)` every step: that read waits for the device (loop.py's docstring: no
host read inside a step). And why not read it only on the steps that log: by then the NaN step has already
updated the weights (one NaN gradient makes every weight AdamW touches NaN), and later steps trained on them.

So the decision is made on the device, in the step, the way the fp16 gradient scaler skips an overflowed step:
`check` sets a 0-d code on the device (0: finite; 1: the loss is not finite; 2: the loss is but a gradient is
not, found by the scaler's own kernel, `_amp_foreach_non_finite_check_and_unscale_` with a scale of 1, which
leaves every gradient's bits as they were), agreed over DDP ranks by a device all-reduce (MAX), and `step` makes
a bad step change nothing:

- a fused optimizer (AdamW on CUDA, what the loop builds there) gets the code as its `found_inf`, as the scaler
  hands it over: the fused kernel skips the update and undoes its step count, on the device;
- otherwise (the CPU's foreach AdamW, or the fp16 scaler's own step, which already skips overflowed gradients
  but not a non-finite loss) the parameters and the optimizer state are copied before the step and put back with
  `torch.where(bad, before, after)`; a state the step created (the first step) goes back to AdamW's initial
  zeros, which is what a fresh state is;
- the module's buffers (BatchNorm statistics, their counters), which the forward pass itself changes, are copied
  before it and put back the same way, in both cases.

With a finite step every `where` picks the new value, so the arithmetic of a run is bit for bit what it was. The
learning-rate schedule and the momentum encoder's EMA step still advance with a skipped step (they are functions
of the step index; the EMA moves towards unchanged online weights), so a resume stays exact.

The codes of the steps since the last read are read together where the loop reads anyway (a metrics row, a
checkpoint, the end): with `--on-nonfinite stop` (the default) the first bad one stops the run with one line
naming its step and its batch's scenarios, before any row or checkpoint after it is written; with `skip` each is
warned about once, counted (`skipped_steps` in metrics.csv from the first one on, and in summary.json with the
step, reason and scenarios), carried through checkpoints, and the run goes on.
"""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass
from typing import Any

import torch
from smartpretrain.train.runtime.launch import Launch, gather_objects
from smartpretrain.train.runtime.precision import Precision
from torch import nn

FINITE, NONFINITE_LOSS, NONFINITE_GRADIENT = 0, 1, 2
REASONS = {NONFINITE_LOSS: "non-finite loss", NONFINITE_GRADIENT: "non-finite gradient"}
MAX_NAMED_STEPS = 1000  # skipped steps named in summary.json (all are counted)
MAX_NAMED_SCENARIOS = 8  # scenario ids a message names (a batch may hold hundreds)


class NonFiniteStop(RuntimeError):
    """`--on-nonfinite stop` met a bad step; the message names it (the CLI prints it as one line)."""


@dataclass
class _Pending:
    step: int
    scenario_ids: list[str]
    codes: torch.Tensor  # [2] int32 on the device: (agreed over ranks, this rank's own)


def _named(ids: list[str]) -> str:
    shown = ", ".join(ids[:MAX_NAMED_SCENARIOS])
    more = f" and {len(ids) - MAX_NAMED_SCENARIOS} more" if len(ids) > MAX_NAMED_SCENARIOS else ""
    return f"scenario{'s' if len(ids) != 1 else ''} {shown or '(none recorded)'}{more}"


class NonFiniteGuard:
    """Finds bad steps on the device, makes them change nothing, and reports them when read (module doc)."""

    def __init__(self, module: nn.Module, precision: Precision, layout: Launch, mode: str = "stop") -> None:
        if mode not in ("stop", "skip"):
            raise ValueError(f"on_nonfinite must be 'stop' or 'skip', got {mode!r}")
        self.module, self.precision, self.layout, self.mode = module, precision, layout, mode
        self.check_gradients = not precision.scaler.is_enabled()  # fp16: an overflowed gradient is the scaler's
        self.pending: list[_Pending] = []
        self.counts: Counter = Counter()
        self.records: list[tuple[int, str, list[str]]] = []
        self.total = 0
        self._buffers: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._saved: list[tuple[torch.Tensor, torch.Tensor | None]] = []
        self._one: torch.Tensor | None = None
        self.last: torch.Tensor | None = None  # the codes of the last step `optimizer_step` guarded

    # --- inside a step: device work only --------------------------------------------------------------------

    def before_forward(self) -> None:
        """Copy the buffers the forward pass may change (on the device)."""
        self._buffers = [(b, b.detach().clone()) for b in self.module.buffers()]

    @torch.no_grad()
    def check(self, loss: torch.Tensor, optimizer: torch.optim.Optimizer) -> torch.Tensor:
        """The step's codes [2] (agreed over ranks, this rank's own) after backward, on the device."""
        code = torch.where(torch.isfinite(loss.detach()).all(), FINITE, NONFINITE_LOSS).to(torch.int32)
        if self.check_gradients:
            grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
            if grads:
                found = torch.zeros(1, dtype=torch.float32, device=grads[0].device)
                if self._one is None or self._one.device != found.device:
                    self._one = torch.ones(1, dtype=torch.float32, device=found.device)
                torch._amp_foreach_non_finite_check_and_unscale_(grads, found, self._one)
                code = torch.where((code == FINITE) & (found[0] > 0), NONFINITE_GRADIENT, code).to(torch.int32)
        own = code.clone()
        if self.layout.distributed:
            torch.distributed.all_reduce(code, op=torch.distributed.ReduceOp.MAX)
        return torch.stack([code, own])

    def optimizer_step(self, optimizer: torch.optim.Optimizer, codes: torch.Tensor) -> None:
        """`precision.step(optimizer)` that changes nothing where `codes` says the step is bad (module doc)."""
        self.last = codes
        bad = codes[0] != FINITE
        if bool(optimizer.defaults.get("fused")) and not self.precision.scaler.is_enabled():
            optimizer.found_inf = bad.to(torch.float32)  # type: ignore[attr-defined]  # the fused kernel skips
            optimizer.grad_scale = None  # type: ignore[attr-defined]
            try:
                self.precision.step(optimizer)
            finally:
                del optimizer.found_inf, optimizer.grad_scale  # type: ignore[attr-defined]
        else:
            saved = self._save_optimizer(optimizer)
            self.precision.step(optimizer)
            self._restore_optimizer(optimizer, saved, bad)
        self._restore_buffers(bad)

    @staticmethod
    def _save_optimizer(optimizer: torch.optim.Optimizer,
                        ) -> list[tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]]:
        out = []
        for group in optimizer.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = {k: v.detach().clone() for k, v in optimizer.state.get(p, {}).items()
                         if isinstance(v, torch.Tensor)}
                out.append((p, p.detach().clone(), state))
        return out

    @staticmethod
    @torch.no_grad()
    def _restore_optimizer(optimizer: torch.optim.Optimizer,
                           saved: list[tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]],
                           bad: torch.Tensor) -> None:
        for p, before, state_before in saved:
            p.copy_(torch.where(bad, before, p))
            for key, value in optimizer.state.get(p, {}).items():
                if isinstance(value, torch.Tensor):
                    old = state_before.get(key)
                    value.copy_(torch.where(bad.to(value.device), torch.zeros_like(value) if old is None else old,
                                            value))

    @torch.no_grad()
    def _restore_buffers(self, bad: torch.Tensor) -> None:
        for buffer, before in self._buffers:
            buffer.copy_(torch.where(bad.to(buffer.device), before, buffer))
        self._buffers = []

    def note(self, step: int, scenario_ids: list[str], codes: torch.Tensor) -> None:
        """Remember the step's codes (still on the device) and its batch's scenarios until the next read."""
        self.pending.append(_Pending(step, list(scenario_ids), codes))

    # --- where the loop reads anyway ---------------------------------------------------------------------------

    def read(self) -> None:
        """Read the codes of the steps since the last read (one host read; every rank calls it at the same point):
        stop on the first bad one (`stop`), or warn, count and name each (`skip`)."""
        if not self.pending:
            return
        pending, self.pending = self.pending, []
        values = torch.stack([p.codes for p in pending]).tolist()
        for entry, (agreed, own) in zip(pending, values):
            if agreed == FINITE:
                continue
            reason = REASONS.get(int(own) or int(agreed), "non-finite value")
            where = f"rank {self.layout.rank}: " if self.layout.distributed else ""
            what = (f"{reason} on {_named(entry.scenario_ids)}" if own != FINITE
                    else f"{reason} on another rank's batch (its line names the scenarios)")
            if self.mode == "stop":
                raise NonFiniteStop(f"{where}step {entry.step}: {what}: the run stopped there, that step's update "
                                    f"not applied and nothing after it saved (resume goes on from the last "
                                    f"checkpoint; --on-nonfinite skip skips such steps)")
            self.total += 1
            self.counts[reason] += 1
            if own != FINITE and len(self.records) < MAX_NAMED_STEPS:
                self.records.append((entry.step, reason, entry.scenario_ids))
            if own != FINITE or self.layout.is_main:
                print(f"warning: {where}step {entry.step}: {what}: update skipped (--on-nonfinite skip)",
                      file=sys.stderr, flush=True)

    def restore(self, state: dict[str, Any]) -> None:
        """The totals and records of the run so far, from a checkpoint (rank 0's: they are global)."""
        counts = state.get("skipped_steps", {})
        self.counts.update({str(k): int(v) for k, v in counts.items()})
        self.total = sum(self.counts.values())
        self.records = [(int(s), str(r), [str(i) for i in ids]) for s, r, ids in state.get("skipped_step_records", [])]

    def merged(self) -> dict[str, Any]:
        """Every rank's records together, for a checkpoint or the summary (a collective)."""
        parts = gather_objects(self.records, self.layout)
        records = sorted({(s, r, tuple(ids)) for part in parts for s, r, ids in part})
        return {"skipped_steps": dict(self.counts),
                "skipped_step_records": [[s, r, list(ids)] for s, r, ids in records[:MAX_NAMED_STEPS]]}
