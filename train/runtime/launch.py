"""Process setup for single-process and `torchrun` runs: device, rank, world size, collective agreement.

A single-process run never touches torch.distributed (the official release calls DDP-only APIs unconditionally,
which breaks plain `python` runs). Under torchrun (RANK/WORLD_SIZE/LOCAL_RANK set) the process group uses NCCL on
GPUs and gloo on CPUs; with NCCL a second, gloo group carries the host-side agreement (distributed.host_group),
so that no per-step flag travels through the GPU. Many nodes: torchrun's rendezvous (`--nnodes N --rdzv-backend
c10d --rdzv-endpoint HOST:PORT`) sets the same variables, so nothing here depends on the node count; every node
must see the run folder (a shared filesystem), since every rank reads the checkpoint it resumes from.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from smartpretrain.train.runtime.distributed import host_group, set_host_group


@dataclass(frozen=True)
class Launch:
    device: torch.device
    rank: int
    world_size: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def pick_device(preference: str, local_rank: int = 0) -> torch.device:
    """`auto` = this process's GPU when there is one, else the CPU."""
    if preference == "auto":
        preference = "cuda" if torch.cuda.is_available() else "cpu"
    if preference == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda was asked for, but torch sees no CUDA device")
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device(preference)


def launch(device: str = "auto") -> Launch:
    """Initialise the process group when started by torchrun; otherwise a one-process layout."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Launch(pick_device(device), 0, 1)
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    chosen = pick_device(device, local_rank)
    if not dist.is_initialized():
        if chosen.type == "cuda":
            torch.cuda.set_device(chosen)
        dist.init_process_group("nccl" if chosen.type == "cuda" else "gloo")
        set_host_group(dist.new_group(backend="gloo") if dist.get_backend() == "nccl" else None)
    return Launch(chosen, dist.get_rank(), dist.get_world_size())


def all_true(flags: list[bool], layout: Launch) -> list[bool]:
    """Element-wise AND of `flags` over all ranks (so every rank takes the same branch: no collective hangs)."""
    if not layout.distributed:
        return list(flags)
    value = torch.tensor([int(f) for f in flags], dtype=torch.int32)  # host values: the host group (module doc)
    dist.all_reduce(value, op=dist.ReduceOp.MIN, group=host_group())
    return [bool(v) for v in value.tolist()]


def mean_over_ranks(values: dict[str, float], layout: Launch, *, summed: tuple[str, ...] = ()) -> dict[str, float]:
    """Values averaged over ranks (those named in `summed` added up), for logging global figures."""
    if not layout.distributed or not values:
        return dict(values)
    names = sorted(values)
    tensor = torch.tensor([values[n] for n in names], dtype=torch.float64)
    dist.all_reduce(tensor, group=host_group())
    return {n: v if n in summed else v / layout.world_size for n, v in zip(names, tensor.tolist())}


def gather_objects(value: Any, layout: Launch) -> list[Any]:
    """`value` of every rank, in rank order (`[value]` alone): small bookkeeping such as stream positions and
    skip records, for rank 0 to write. Every rank must call it at the same point."""
    if not layout.distributed:
        return [value]
    gathered: list[Any] = [None] * layout.world_size
    dist.all_gather_object(gathered, value, group=host_group())
    return gathered


def finished(layout: Launch) -> None:
    """Wait until every rank is done: a rank that tears its process group down while a peer still talks to it
    can abort the peer (seen with gloo: "terminate called without an active exception"). Only after a run that
    ended normally: after an error a barrier could wait forever on a rank that died."""
    if layout.distributed and dist.is_initialized():
        dist.barrier()


def shutdown(layout: Launch) -> None:
    if layout.distributed and dist.is_initialized():
        set_host_group(None)
        dist.destroy_process_group()
