"""AdamW with the usual two parameter groups and a warm-up + cosine learning-rate schedule.

No weight decay on norms, biases and embeddings: decaying a LayerNorm gain or an embedding table towards zero is a
regulariser nobody wants. The split is decided by module type and parameter rank, not by matching names, so a new
backbone gets it right without a list to maintain. (The official SmartPretrain release ramps weight decay in a way
that overwrites its own no-decay group; here the groups are fixed once.)
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn

_NO_DECAY_MODULES = (nn.Embedding, nn.LayerNorm, nn.GroupNorm, nn.modules.batchnorm._BatchNorm)


def parameter_groups(modules: Iterable[nn.Module], weight_decay: float) -> list[dict]:
    """Trainable parameters of `modules` in a decay group (weights of linear/conv/attention layers) and a no-decay
    group (biases, norm parameters, embeddings, and any learnable token or 1-D parameter)."""
    decay, no_decay, seen = [], [], set()
    for root in modules:
        for module in root.modules():
            for name, param in module.named_parameters(recurse=False):
                if not param.requires_grad or id(param) in seen:
                    continue
                seen.add(id(param))
                # decay only layer weights (`weight`, MultiheadAttention's `in_proj_weight`, ...); learnable tokens
                # and queries (HiVT's cls token: a [1, D] Parameter on a container) are embeddings
                is_layer_weight = name == "weight" or name.endswith("_weight")
                exempt = isinstance(module, _NO_DECAY_MODULES) or not is_layer_weight or param.ndim <= 1
                (no_decay if exempt else decay).append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def warmup_cosine(step: int, total_steps: int, warmup_steps: int, final_fraction: float = 0.0) -> float:
    """LR multiplier: linear from 0 to 1 over `warmup_steps`, then cosine down to `final_fraction` at the end."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_optimizer(modules: Iterable[nn.Module], *, lr: float, weight_decay: float, total_steps: int,
                    warmup_steps: int) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW over the two groups and its per-step scheduler (call `scheduler.step()` after each optimizer step)."""
    optimizer = torch.optim.AdamW(parameter_groups(modules, weight_decay), lr=lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: warmup_cosine(step, total_steps, warmup_steps))
    return optimizer, scheduler
