"""Losses per source dataset in a mixed run: `tcl/<dataset>`, `trl/<dataset>`, `loss/<dataset>` (the MAE's
`future_loss/<dataset>`, ...) beside the totals, in metrics.csv and TensorBoard.

Why: a loss averaged over a mix of datasets moves when the mix of a batch moves (one batch mostly AV1, the next
mostly AV2), so its curve cannot tell learning from data order. Each source's own curve can.

How. A batch carries, per training item (an agent of a window pair, a scene of the MAE), a small integer code of
its scenario's dataset, and the code → name table (train/data/sources.py: the datasets of the run's shard sets,
from their manifests, in the order given; the same table on every rank). A loss computes its per-item terms once,
reduces them to the total exactly as before, and also returns, per term, their sum and count per source
(`source_terms`: [S] tensors, detached, computed on the device: no host read inside a step). `SourceTally` adds
these up over the steps since the previous metrics row and, on a logging step only, reads them (the host read of
that step), sums them over ranks (every rank sends every (term, source) pair of the run's fixed table, zeros
included, so the collective always pairs up) and divides: `<term>/<dataset>` is the mean of that term over the
source's items of every rank and every step since the previous row — the count-weighted average, so with
`--log-every 1` the count-weighted mean of the per-source values is the logged total. `count/<dataset>` is the
number of items behind `loss/<dataset>` (agents for SmartPretrain, scenes for the MAE) over those steps and ranks.

A source with no item since the previous row logs nothing for that row (an empty metrics.csv cell, no TensorBoard
point), never a 0 that would read as a perfect loss; metrics.csv takes columns appearing later (RunFolder.log
rewrites the file with the union of the columns).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from smartpretrain.train.runtime.launch import Launch, mean_over_ranks

SUM_PREFIX = "source_sum/"  # loss-dict keys of [S] sums per source (ndim 1: the loop's scalar logging skips them)
COUNT_PREFIX = "source_count/"
COUNT_COLUMN = "count"  # count/<dataset>: the items behind loss/<dataset>


def source_terms(name: str, values: torch.Tensor, codes: torch.Tensor, num_sources: int,
                 counts: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """{sum key: Σ values per source [S], count key: items per source [S]} for a term `name`. `values` [n] are the
    per-item terms in the units of the logged total, `codes` [n] their sources; `counts` [n] weights each item in
    the count (default 1 each: e.g. the number of points behind a row's summed error). Detached; no host read."""
    values = values.detach().float()
    weights = torch.ones_like(values) if counts is None else counts.detach().float()
    codes = codes.to(values.device)
    zeros = values.new_zeros(num_sources)
    return {SUM_PREFIX + name: zeros.index_add(0, codes, values),
            COUNT_PREFIX + name: zeros.index_add(0, codes, weights)}


class SourceTally:
    """Per-source sums and counts of every term since the last metrics row (module docstring)."""

    def __init__(self, sources: Sequence[str]) -> None:
        self.sources = tuple(sources)
        self.sums: dict[str, torch.Tensor] = {}
        self.counts: dict[str, torch.Tensor] = {}

    def add(self, losses: Mapping[str, torch.Tensor], bad: torch.Tensor | None = None) -> None:
        """Add one step's per-source terms (device tensors; nothing is read back here). `bad` (a 0-d bool on the
        device): the step was skipped as non-finite (runtime/nonfinite.py), so its terms count as none."""
        for key, value in losses.items():
            for prefix, store in ((SUM_PREFIX, self.sums), (COUNT_PREFIX, self.counts)):
                if not key.startswith(prefix):
                    continue
                if value.shape != (len(self.sources),):
                    raise ValueError(f"{key}: {tuple(value.shape)} values for the run's {len(self.sources)} "
                                     f"sources ({', '.join(self.sources)})")
                term = key[len(prefix):]
                value = value.detach() if bad is None else torch.where(bad, 0.0, value.detach())
                store[term] = value if term not in store else store[term] + value

    def row(self, layout: Launch) -> dict[str, float]:
        """`<term>/<dataset>` and `count/<dataset>` since the last row, over all ranks; then starts again. The host
        reads of a logging step, and a collective: every rank calls it at the same step."""
        keys = [(kind, term) for kind, store in (("sum", self.sums), ("count", self.counts)) for term in store]
        stores = {"sum": self.sums, "count": self.counts}
        values = torch.stack([stores[kind][term] for kind, term in keys]).tolist() if keys else []  # one read
        flat = {f"{kind}\t{term}\t{source}": float(value)
                for (kind, term), row in zip(keys, values) for source, value in zip(self.sources, row)}
        self.sums, self.counts = {}, {}
        total = mean_over_ranks(flat, layout, summed=tuple(flat))
        out: dict[str, float] = {}
        terms = sorted({key.split("\t")[1] for key in total}, key=lambda t: (t != "loss", t))
        for source in self.sources:
            for term in terms:
                count = total.get(f"count\t{term}\t{source}", 0.0)
                if count > 0:
                    out[f"{term}/{source}"] = total[f"sum\t{term}\t{source}"] / count
            count = total.get(f"count\tloss\t{source}", 0.0)
            if count > 0:
                out[f"{COUNT_COLUMN}/{source}"] = count
        return out
