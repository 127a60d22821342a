"""Graph operations in plain torch: radius graphs and attention aggregation over edges.

torch-geometric's radius/knn need pyg-lib, which PyPI lacks, and a backbone should not depend on a compiled
extension for something this small. Radius queries are computed group by group (a group = one scene, or one
scene at one time step) on dense padded blocks, so the cost is Σ_g |src_g|·|dst_g| rather than |src|·|dst| over
the whole batch, and nodes of different groups can never be joined.

Edge convention everywhere: `edge_index[0]` = source j (sends the message), `edge_index[1]` = destination i
(receives it). Softmax and sums aggregate over the edges that share a destination.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import torch
from smartpretrain.train.runtime.precision import full_precision

_CHUNK_ELEMENTS = 1 << 24
T = TypeVar("T")


def _dense_layout(batch: torch.Tensor, num_groups: int, max_size: int | None) -> tuple[torch.Tensor, int]:
    """Rank of each node inside its group, and the block width (`max_size`, or the largest group: a host read),
    for scattering nodes into [G, width] blocks."""
    counts = torch.zeros(num_groups, dtype=torch.long, device=batch.device).index_add_(
        0, batch, torch.ones_like(batch))  # bincount would size its output from the values (a host read)
    order = torch.argsort(batch, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(batch)
    rank[order] = torch.arange(batch.numel(), device=batch.device) - starts[batch[order]]
    if max_size is None:
        max_size = int(counts.max()) if counts.numel() else 0
    return rank, max_size


def _eager_under_compile(function: Callable[..., T]) -> Callable[..., T]:
    """`function`, run eagerly outside torch.compile's graphs when traced (data-dependent: here the edge count sizes
    the result, a graph break either way). The excluded copy is made on the first traced call, not at import:
    `torch.compiler.disable` imports torch._dynamo, ~1.5 s that every process importing a backbone paid, compiled
    or not."""
    excluded: list[Callable[..., T]] = []

    @functools.wraps(function)
    def run(*args: Any, **kwargs: Any) -> T:
        if not torch.compiler.is_compiling():
            return function(*args, **kwargs)
        if not excluded:
            excluded.append(torch.compiler.disable(function))
        return excluded[0](*args, **kwargs)

    return run


@_eager_under_compile
def radius(
    src_pos: torch.Tensor,
    dst_pos: torch.Tensor,
    r: float,
    src_batch: torch.Tensor | None = None,
    dst_batch: torch.Tensor | None = None,
    *,
    src_mask: torch.Tensor | None = None,
    dst_mask: torch.Tensor | None = None,
    num_groups: int | None = None,
    src_max_size: int | None = None,
    dst_max_size: int | None = None,
    exclude_self: bool = False,
) -> torch.Tensor:
    """Edges (j, i) with ‖src_pos[j] − dst_pos[i]‖ < r, j and i in the same group, both masks True.

    Strict `<` as HiVT's distance filter. `src_batch`/`dst_batch` [S]/[D] int64 group ids (None: one group);
    the masks drop nodes. `exclude_self`: no edge (j, j) (src and dst the same node set). Returns int64 [2, E]
    sorted by (group, source, destination), built on the device the positions are on.

    Host reads: the edge count (one `nonzero`: it sizes the result, so it cannot be avoided), and, only when
    they are not given, `num_groups` and the largest group of each side (`src_max_size`/`dst_max_size`, upper
    bounds are enough: a collate knows them on the host). Masked nodes are masked in the blocks rather than
    selected out, which would be a host read each.
    """
    device = src_pos.device
    if src_batch is None:
        src_batch = torch.zeros(src_pos.shape[0], dtype=torch.long, device=device)
    if dst_batch is None:
        dst_batch = torch.zeros(dst_pos.shape[0], dtype=torch.long, device=device)
    if src_pos.shape[0] == 0 or dst_pos.shape[0] == 0:
        return torch.empty(2, 0, dtype=torch.long, device=device)
    if num_groups is None:
        num_groups = int(max(src_batch.max(), dst_batch.max())) + 1
    s_rank, s_max = _dense_layout(src_batch, num_groups, src_max_size)
    d_rank, d_max = _dense_layout(dst_batch, num_groups, dst_max_size)
    src_idx = torch.arange(src_pos.shape[0], device=device)
    dst_idx = torch.arange(dst_pos.shape[0], device=device)
    if src_mask is not None:
        src_idx = torch.where(src_mask, src_idx, -1)
    if dst_mask is not None:
        dst_idx = torch.where(dst_mask, dst_idx, -1)
    # Dense blocks: [G, max_size] node ids (-1 = padding or masked) and positions.
    s_ids = torch.full((num_groups, s_max), -1, dtype=torch.long, device=device)
    d_ids = torch.full((num_groups, d_max), -1, dtype=torch.long, device=device)
    s_ids[src_batch, s_rank] = src_idx
    d_ids[dst_batch, d_rank] = dst_idx
    dim = src_pos.shape[-1]
    s_dense = src_pos.new_zeros(num_groups, s_max, dim)
    d_dense = dst_pos.new_zeros(num_groups, d_max, dim)
    s_dense[src_batch, s_rank] = src_pos
    d_dense[dst_batch, d_rank] = dst_pos
    # Squared distances by explicit differences (cdist's matmul path loses precision near the boundary), a
    # chunk of groups at a time so that the [g, S, D, dim] temporary stays bounded (~_CHUNK_ELEMENTS floats);
    # the boolean blocks of all chunks first, then one `nonzero` for the whole graph.
    close = torch.empty(num_groups, s_max, d_max, dtype=torch.bool, device=device)
    step = max(1, _CHUNK_ELEMENTS // max(1, s_max * d_max * dim))
    for g0 in range(0, num_groups, step):
        sl = slice(g0, g0 + step)
        dist2 = (s_dense[sl, :, None, :] - d_dense[sl, None, :, :]).square().sum(-1)
        within = (dist2 < r * r) & (s_ids[sl, :, None] >= 0) & (d_ids[sl, None, :] >= 0)
        if exclude_self:
            within &= s_ids[sl, :, None] != d_ids[sl, None, :]
        close[sl] = within
    g, a, b = close.nonzero(as_tuple=True)
    return torch.stack([s_ids[g, a], d_ids[g, b]])


def radius_graph(
    pos: torch.Tensor,
    r: float,
    batch: torch.Tensor | None = None,
    *,
    mask: torch.Tensor | None = None,
    loop: bool = False,
    num_groups: int | None = None,
    max_size: int | None = None,
) -> torch.Tensor:
    """Edges (j, i) between nodes of one point set closer than r within a group; self loops only if `loop`.
    `max_size`: an upper bound of the group sizes, known on the host (see `radius`)."""
    return radius(pos, pos, r, batch, batch, src_mask=mask, dst_mask=mask, num_groups=num_groups,
                  src_max_size=max_size, dst_max_size=max_size, exclude_self=not loop)


def complete_graph(
    batch: torch.Tensor, *, mask: torch.Tensor | None = None, num_groups: int | None = None,
    max_size: int | None = None,
) -> torch.Tensor:
    """All ordered pairs (j, i), j ≠ i, of masked nodes in the same group (HiVT's global interaction graph)."""
    pos = torch.zeros(batch.shape[0], 1, device=batch.device)
    return radius_graph(pos, 1.0, batch, mask=mask, num_groups=num_groups, max_size=max_size)


def segment_softmax(scores: torch.Tensor, index: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """Softmax of `scores` [E, ...] over the edges sharing a destination `index` [E] (numerically stable), in
    float32 whatever the scores' precision (its sums run over every edge of a node; runtime/precision.py)."""
    scores = full_precision(scores)
    shape = (num_nodes, *scores.shape[1:])
    expanded = index.view(-1, *([1] * (scores.dim() - 1))).expand_as(scores)
    # The shift is a constant per destination: detaching it changes no gradient and saves a scatter backward.
    peak = scores.new_full(shape, float("-inf")).scatter_reduce(0, expanded, scores.detach(), "amax",
                                                                include_self=True)
    exp = (scores - peak.index_select(0, index)).exp()
    total = scores.new_zeros(shape).index_add_(0, index, exp)
    return exp / total.index_select(0, index).clamp_min(1e-16)


def scatter_sum(values: torch.Tensor, index: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """Sum of edge `values` [E, ...] per destination `index` [E] → [num_nodes, ...] (zero where no edge)."""
    return values.new_zeros(num_nodes, *values.shape[1:]).index_add_(0, index, values)


def take(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows `index` of `values`: index_select, whose backward (index_add) is much faster on CPU than that of
    advanced indexing (an accumulating index_put)."""
    return values.index_select(0, index)
