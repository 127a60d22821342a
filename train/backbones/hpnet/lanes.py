"""Which lanes an HPNet sample holds, and the lane-lane edges of its map encoder.

The map is static, so a crop that depends only on the observed history positions is causal. The lane graph follows
the official preprocessing's directions: an adjacent edge runs from a left/right neighbour to the lane, a
predecessor edge from a predecessor to the lane, a successor edge from a successor to the lane; k-hop edges are
the pairs joined by a path of exactly k such edges (k = 1..num_hops), each hop count its own edge.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree
from smartpretrain.schema import EdgeType, Scenario

EDGE_ADJACENT, EDGE_PREDECESSOR, EDGE_SUCCESSOR = 0, 1, 2


def lanes_near(points: np.ndarray, offsets: np.ndarray, candidates: np.ndarray, centres: np.ndarray,
               radius: float) -> np.ndarray:
    """The candidate polylines (ascending) with a point closer than `radius` to some point of `centres` [P, 2]."""
    if candidates.size == 0 or centres.size == 0:
        return candidates[:0]
    tree = cKDTree(np.unique(centres, axis=0))
    owner = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
    wanted = np.zeros(offsets.size - 1, dtype=bool)
    wanted[candidates] = True
    mine = wanted[owner]
    distance, _ = tree.query(points[mine], k=1, distance_upper_bound=radius)
    near = np.zeros(offsets.size - 1, dtype=bool)
    near[owner[mine][distance < radius]] = True
    return candidates[near[candidates]]


def lanes_in_box(points: np.ndarray, offsets: np.ndarray, candidates: np.ndarray, centres: np.ndarray,
                 margin: float) -> np.ndarray:
    """parity=official: the candidate polylines (ascending) whose bounding box overlaps (closed intervals) the
    axis-aligned square around the centre of `centres`' bounding box, of half-side max(half width, half height)
    + `margin` (the official HPNet crop: argoverse-api's get_lane_ids_in_xy_bbox)."""
    if candidates.size == 0 or centres.size == 0:
        return candidates[:0]
    low, high = centres.min(axis=0), centres.max(axis=0)
    centre, half = (low + high) / 2, float(((high - low) / 2).max()) + margin
    # bounds of each candidate: reduce over [start, end) pairs (every other reduceat row; one padding row so that
    # an end at the last point is a valid index)
    padded = np.concatenate([points, points[-1:]])
    pairs = np.stack([offsets[candidates], offsets[candidates + 1]], axis=1).reshape(-1)
    box_low = np.minimum.reduceat(padded, pairs)[::2]
    box_high = np.maximum.reduceat(padded, pairs)[::2]
    overlap = ((box_low <= centre + half) & (box_high >= centre - half)).all(axis=1)
    return candidates[overlap]


def lane_graph(scenario: Scenario, lanes: np.ndarray, num_hops: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lane-lane edges among `lanes` (polyline indices; rows = their order): index [2, E] int64 (source,
    destination), hop [E] float32, type [E] int64 (adjacent / predecessor / successor)."""
    count = lanes.size
    row = np.full(scenario.num_polylines, -1, dtype=np.int64)
    row[lanes] = np.arange(count)
    edges = scenario.edge_index.astype(np.int64).reshape(-1, 2)
    kinds = scenario.edge_type.astype(np.int64)
    # A schema edge (a, b, R) says "b is the R of a"; the official edge runs from b to a.
    src, dst = row[edges[:, 1]], row[edges[:, 0]]
    kept = (src >= 0) & (dst >= 0)

    def relation(types: tuple[int, ...]) -> sparse.csr_matrix:
        pick = kept & np.isin(kinds, types)
        ones = np.ones(int(pick.sum()), dtype=np.float32)
        matrix = sparse.csr_matrix((ones, (src[pick], dst[pick])), shape=(count, count))
        matrix.sum_duplicates()
        matrix.data[:] = 1.0
        return matrix

    out_index, out_hop, out_type = [], [], []

    def add(matrix: sparse.csr_matrix, hop: int, kind: int) -> None:
        coo = matrix.tocoo()
        order = np.lexsort((coo.col, coo.row))
        out_index.append(np.stack([coo.row[order], coo.col[order]]).astype(np.int64))
        out_hop.append(np.full(order.size, hop, dtype=np.float32))
        out_type.append(np.full(order.size, kind, dtype=np.int64))

    add(relation((EdgeType.LEFT_NEIGHBOR, EdgeType.RIGHT_NEIGHBOR)), 1, EDGE_ADJACENT)
    for types, kind in (((EdgeType.PREDECESSOR,), EDGE_PREDECESSOR), ((EdgeType.SUCCESSOR,), EDGE_SUCCESSOR)):
        step = relation(types)
        reach = step
        for hop in range(1, num_hops + 1):
            add(reach, hop, kind)
            reach = reach @ step
            reach.sum_duplicates()
            reach.eliminate_zeros()
            reach.data[:] = 1.0
    return np.concatenate(out_index, axis=1), np.concatenate(out_hop), np.concatenate(out_type)
