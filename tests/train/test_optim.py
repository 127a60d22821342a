"""Parameter groups (what gets weight decay) and the warm-up + cosine schedule, against hand-derived values."""

from __future__ import annotations

import math

import pytest
import torch
from smartpretrain.train.optim import build_optimizer, parameter_groups, warmup_cosine
from torch import nn


class Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.embed = nn.Embedding(5, 4)
        self.cls_token = nn.Parameter(torch.zeros(1, 4))
        self.linear = nn.Linear(4, 4)
        self.norm = nn.LayerNorm(4)
        self.bn = nn.BatchNorm1d(4)
        self.attn = nn.MultiheadAttention(4, 2)
        self.frozen = nn.Linear(4, 4)
        self.frozen.requires_grad_(False)


def test_decay_only_on_layer_weights() -> None:
    toy = Toy()
    decay, no_decay = parameter_groups([toy], 0.1)
    name_of = {id(p): n for n, p in toy.named_parameters()}
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    assert sorted(name_of[id(p)] for p in decay["params"]) == [
        "attn.in_proj_weight", "attn.out_proj.weight", "linear.weight"]
    assert sorted(name_of[id(p)] for p in no_decay["params"]) == [
        "attn.in_proj_bias", "attn.out_proj.bias", "bn.bias", "bn.weight", "cls_token", "embed.weight",
        "linear.bias", "norm.bias", "norm.weight"]


def test_warmup_then_cosine() -> None:
    total, warm = 100, 10
    assert warmup_cosine(0, total, warm) == pytest.approx(0.1)
    assert warmup_cosine(9, total, warm) == pytest.approx(1.0)
    assert warmup_cosine(10, total, warm) == pytest.approx(1.0)
    assert warmup_cosine(55, total, warm) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.5)))
    assert warmup_cosine(100, total, warm) == pytest.approx(0.0, abs=1e-12)
    optimizer, scheduler = build_optimizer([Toy()], lr=2e-3, weight_decay=0.0, total_steps=total, warmup_steps=warm)
    lrs = []
    for _ in range(total):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == pytest.approx(2e-4) and max(lrs) == pytest.approx(2e-3) and lrs[-1] < 1e-5
