"""Numeric precision of a training step: autocast to bf16 or fp16 around the forward pass, fp32 everywhere it matters.

`--precision auto` (the default) is bf16 on a CUDA device that supports it and fp32 elsewhere: the CPU (autocast
there is slow and exists for tests) and older GPUs (fp16 needs loss scaling and can overflow, so it is only used
when asked for). fp16 brings a GradScaler; bf16 has fp32's exponent range and needs none.

What stays fp32 under autocast, and why:
- The weights and the optimizer state (autocast casts per op; the parameters are never converted), the EMA.
- The losses (TCL's similarities divided by τ = 0.07 and its logsumexp, TRL, each backbone's own loss): a bf16
  loss has ~3 significant digits, too few to compare steps or to sum over thousands of agents. `in_fp32`
  turns autocast off and casts the inputs to float32.
- Normalisation statistics: GlobalBatchNorm's mean and variance (ssl/heads.py) and the softmax over graph edges
  (backbones/layers/graph.py), whose sums run over many terms.

TF32 (`allow_tf32` matmuls and convolutions) is turned on for fp32 matmuls on Ampere and newer GPUs (compute
capability >= 8): a 10-bit mantissa inside matmuls only, as most vision and transformer training runs use it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
from smartpretrain.train.runtime.precision_modes import PRECISIONS

Result = TypeVar("Result")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_precision(requested: str, device: torch.device) -> str:
    """The precision a run uses: `auto` → bf16 on a CUDA device with bf16 support, else fp32."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {requested!r}")
    if requested != "auto":
        return requested
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return "bf16"
    return "fp32"


def enable_tf32(device: torch.device) -> bool:
    """TF32 matmuls and convolutions on an Ampere-or-newer CUDA device; returns whether they were turned on."""
    if device.type != "cuda":
        return False
    major, _ = torch.cuda.get_device_capability(device)
    if major < 8:
        return False
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    return True


@dataclass
class Precision:
    """The autocast context and gradient scaler of a resolved precision on one device."""

    name: str  # fp32, bf16 or fp16
    device: torch.device

    def __post_init__(self) -> None:
        if self.name not in ("fp32", "bf16", "fp16"):
            raise ValueError(f"resolve the precision first (fp32, bf16 or fp16), got {self.name!r}")
        # The scaler is enabled for fp16 only; disabled, its methods pass the loss and the step straight through.
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.name == "fp16")

    @property
    def dtype(self) -> torch.dtype:
        return _DTYPES.get(self.name, torch.float32)

    def autocast(self) -> AbstractContextManager[Any]:
        """The context the forward pass (and the losses, which leave it themselves) runs in."""
        if self.name == "fp32":
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.dtype)

    def backward(self, loss: torch.Tensor) -> None:
        self.scaler.scale(loss).backward()

    def clip_grad_norm(self, optimizer: torch.optim.Optimizer, max_norm: float) -> None:
        """Clip the optimizer's gradients to a total L2 norm of `max_norm`, measured on the true (unscaled)
        gradients under fp16; the norm stays on the device (no host read)."""
        self.scaler.unscale_(optimizer)
        params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        torch.nn.utils.clip_grad_norm_(params, max_norm)

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        """optimizer.step() through the scaler (fp16: skipped when a gradient overflowed), then its update."""
        self.scaler.step(optimizer)
        self.scaler.update()

    def state_dict(self) -> dict[str, Any]:
        return self.scaler.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            self.scaler.load_state_dict(state)


_HALF = (torch.float16, torch.bfloat16)


def full_precision(value: Any) -> Any:
    """A half-precision (bf16, fp16) tensor as float32; anything else (float32, float64, integers, non-tensors)
    as it is."""
    if isinstance(value, torch.Tensor) and value.dtype in _HALF:
        return value.float()
    return value


def _device_type(values: Iterable[Any]) -> str:
    return next((v.device.type for v in values if isinstance(v, torch.Tensor)), "cpu")


def in_fp32(function: Callable[..., Result]) -> Callable[..., Result]:
    """Run `function` with autocast off and its half-precision (bf16, fp16) tensor arguments cast to float32
    (losses and statistics; module doc). Gradients flow through the casts back to the half-precision inputs."""

    @functools.wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Result:
        device_type = _device_type([*args, *kwargs.values()])
        with torch.autocast(device_type=device_type, enabled=False):
            return function(*map(full_precision, args), **{k: full_precision(v) for k, v in kwargs.items()})

    return wrapper


@contextmanager
def autocast_off(device: torch.device | str) -> Iterator[None]:
    """A block computed in the dtypes of its inputs (cast half-precision ones first: `full_precision(x)`)."""
    with torch.autocast(device_type=torch.device(device).type, enabled=False):
        yield
