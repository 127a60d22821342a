"""The probes as a loop observer: `sp-train pretrain --probe-every N --probe-shards VAL`."""

from __future__ import annotations

import torch
from smartpretrain.train.backbones.base import Backbone
from smartpretrain.train.probe.heldout import HeldOutSet
from smartpretrain.train.probe.probes import run_probes
from smartpretrain.train.runtime.observer import StepObserver

PREFIX = "probe/"  # metrics.csv columns and TensorBoard tags: probe/retrieval_top1, probe/probe_ade, ...


class ProbeObserver(StepObserver):
    """Probes `backbone` (the online encoder: the EMA lags far behind it in short runs) on a held-out set read
    once, when the observer is made."""

    def __init__(self, backbone: Backbone, heldout: HeldOutSet, every: int, device: torch.device,
                 batch_size: int) -> None:
        super().__init__(every)
        if not heldout.pairs and not heldout.scenarios:
            raise ValueError(f"the probe shards give nothing to probe ({dict(heldout.skipped)})")
        self.backbone, self.heldout, self.device, self.batch_size = backbone, heldout, device, batch_size

    def observe(self, step: int) -> dict[str, float]:
        values = run_probes(self.backbone, self.heldout, self.device, self.batch_size)
        return {PREFIX + name: round(value, 6) for name, value in values.items()}
