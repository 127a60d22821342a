"""Cross-window retrieval: is an agent's embedding in window t closest to its own embedding in window t'?

That is what TCL trains for, measured without its projection heads and on held-out scenarios. Candidates are every
agent of every window t' of the batch (not only the same scene), so chance is 1 / candidates; ties (a collapsed
encoder gives many) are broken at random in expectation, so a constant embedding scores exactly chance.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class RetrievalCounts:
    """Sums over queries of the hit probabilities and of chance; `add` them over batches, then read the rates."""

    queries: int = 0
    hits: dict[int, float] | None = None
    chance: dict[int, float] | None = None

    def add(self, other: RetrievalCounts) -> RetrievalCounts:
        keys = set(self.hits or {}) | set(other.hits or {})
        return RetrievalCounts(
            self.queries + other.queries,
            {k: (self.hits or {}).get(k, 0.0) + (other.hits or {}).get(k, 0.0) for k in keys},
            {k: (self.chance or {}).get(k, 0.0) + (other.chance or {}).get(k, 0.0) for k in keys})

    def rates(self) -> dict[str, float]:
        if not self.queries or self.hits is None or self.chance is None:
            return {}
        out: dict[str, float] = {}
        for k in sorted(self.hits):
            out[f"retrieval_top{k}"] = self.hits[k] / self.queries
            out[f"retrieval_chance_top{k}"] = self.chance[k] / self.queries
        out["retrieval_queries"] = float(self.queries)
        return out


def retrieval_counts(queries: torch.Tensor, candidates: torch.Tensor, correct: torch.Tensor,
                     ks: tuple[int, ...] = (1, 5)) -> RetrievalCounts:
    """`queries` [Q, D] (agents of windows t), `candidates` [C, D] (all agents of windows t'), `correct` [Q] the
    candidate row of each query's own agent. Ranks by cosine similarity."""
    if queries.shape[0] == 0 or candidates.shape[0] == 0:
        return RetrievalCounts(0, {k: 0.0 for k in ks}, {k: 0.0 for k in ks})
    q = torch.nn.functional.normalize(queries.double(), dim=-1)
    c = torch.nn.functional.normalize(candidates.double(), dim=-1)
    similarity = q @ c.T  # [Q, C]
    own = similarity.gather(1, correct.view(-1, 1))
    ahead = (similarity > own).sum(dim=1).double()  # candidates strictly more similar than the right one
    tied = (similarity == own).sum(dim=1).double()  # the right one included
    n = float(candidates.shape[0])
    hits, chance = {}, {}
    for k in ks:
        # the right one's position is uniform over [ahead, ahead + tied): P(position < k)
        hits[k] = float(((k - ahead).clamp(min=0).minimum(tied) / tied).sum())
        chance[k] = min(k, n) / n * queries.shape[0]
    return RetrievalCounts(int(queries.shape[0]), hits, chance)
