"""Polyline resampling to a fixed spacing, vectorized over all polylines of a scenario.

Contract (SCHEMA.md, "Map"): every output point lies on the source polyline; both end points are kept; between
kept source vertices the points are equally spaced along the arc, never more than `spacing` apart; a source vertex
is kept as well wherever dropping it would move the polyline by more than `tolerance` (sharp corners of
crosswalks and drivable areas), so the resampled shape stays within `tolerance` of the source.

Cost: on maps of ~20k points numpy's per-call overhead and the temporaries, not the arithmetic, are the cost, so
the first pass works on the source arrays in place of a gathered copy of its pieces (the values are the same, see
`resample_polylines`), and a source vertex's exact deviation is computed only in pieces where a cheap geometric
bound does not already rule out a deviation above `tolerance` (`_far_vertices`).
"""

from __future__ import annotations

import numpy as np

DEFAULT_TOLERANCE_M = 0.05


def _steps(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step from each point to the next [P,3] and its length [P] (einsum: several times faster than
    np.linalg.norm(axis=1) here).

    The last point's step is zero: padded to P rows, a gather at any point index needs no clamping. The caller
    zeroes the lengths of steps that are not segments (between polylines or pieces) before taking the arc.
    """
    seg = np.empty_like(points)
    np.subtract(points[1:], points[:-1], out=seg[:-1])
    seg[-1:] = 0.0
    seg_len = np.empty(len(points))
    seg_len[-1:] = 0.0
    if len(points) > 1:
        steps = seg_len[:-1]
        np.einsum("ij,ij->i", seg[:-1], seg[:-1], out=steps)
        np.sqrt(steps, out=steps)
    return seg, seg_len


def _arc(seg_len: np.ndarray) -> np.ndarray:
    """Running arc length at each point (sequential sum, so inserting zero-length steps changes no value)."""
    arc = np.empty(len(seg_len))
    arc[:1] = 0.0
    np.cumsum(seg_len[:-1], out=arc[1:])
    return arc


def _resample_pieces(points: np.ndarray, seg: np.ndarray, seg_len: np.ndarray, arc: np.ndarray,
                     starts: np.ndarray, ends: np.ndarray, spacing: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Equal arc-length resampling of the pieces points[starts[i]:ends[i] + 1]: points, offsets, and per piece its
    start arc, step and number of steps (for `_far_vertices`).

    `seg`, `seg_len` and `arc` are `_steps` / `_arc` of `points`, with zero lengths between pieces that follow each
    other in `points` (a piece's values depend only on its own points and arc).
    """
    start_arc = arc[starts]
    length = arc[ends] - start_arc
    pieces = np.maximum(np.ceil(length / spacing - 1e-9), 1).astype(np.int64)
    pieces[length <= 0] = 0  # a single point (or a degenerate polyline) stays one point
    counts = pieces + 1
    new_offsets = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=new_offsets[1:])
    first_out = np.repeat(new_offsets[:-1], counts)  # before the arange: negative counts (NaN input) raise here
    step = np.divide(length, pieces, out=np.zeros_like(length), where=pieces > 0)
    target = np.arange(new_offsets[-1], dtype=np.float64)
    target -= first_out
    target *= np.repeat(step, counts)
    target += np.repeat(start_arc, counts)
    # The segment containing each target, kept inside the target's own piece.
    seg_index = np.searchsorted(arc, target, side="right")
    seg_index -= 1
    np.maximum(seg_index, np.repeat(starts, counts), out=seg_index)
    np.minimum(seg_index, np.repeat(np.maximum(ends - 1, starts), counts), out=seg_index)
    seg_len_at = np.take(seg_len, seg_index)
    target -= np.take(arc, seg_index)
    frac = np.divide(target, seg_len_at, out=np.zeros_like(target), where=seg_len_at > 0)
    np.clip(frac, 0.0, 1.0, out=frac)
    out = np.take(points, seg_index, axis=0)
    delta = np.take(seg, seg_index, axis=0)  # points[seg_index + 1] - points[seg_index], as computed in `_steps`
    for c in range(3):  # a column at a time: twice as fast as broadcasting frac[:, None] over rows of three
        delta[:, c] *= frac
    out += delta
    out[new_offsets[1:] - 1] = np.take(points, ends, axis=0)  # end points exactly, not up to rounding
    out[new_offsets[:-1]] = np.take(points, starts, axis=0)
    return out, new_offsets, start_arc, step, pieces


def _far_vertices(points: np.ndarray, arc: np.ndarray, starts: np.ndarray, ends: np.ndarray, start_arc: np.ndarray,
                  step: np.ndarray, pieces: np.ndarray, out: np.ndarray, new_offsets: np.ndarray, tolerance: float,
                  scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Source vertices (index into `points`, and their piece) farther than `tolerance` from the resampled segment
    spanning their arc position.

    Bound first: a vertex between resampled points a and b lies on a path of length `step` from a to b, so inside
    the ellipse with foci a, b and major axis `step`, hence within sqrt(step^2 - |ab|^2) / 2 of segment ab. Only
    pieces with a segment whose bound (with a margin far above the rounding of arc, positions and bound, which grows
    with `scale` and the number of points) exceeds the tolerance get the exact distance; a degenerate piece (no
    segment) has its vertices on its one point. Per vertex the exact distance is the same computation whichever
    vertices are computed, so the result is the same as computing every vertex.
    """
    margin = 1e-6 + 4e-16 * (len(points) + 16) * (scale + abs(float(arc[-1])))
    if tolerance - margin > 0 and np.isfinite(margin) and len(out) > 1:
        d = np.subtract(out[1:], out[:-1])
        d *= d
        chord2 = d[:, 0] + d[:, 1]
        chord2 += d[:, 2]
        reach = step + margin
        reach *= reach
        slack = np.repeat(reach, pieces + 1)[:-1]
        slack -= chord2
        fail = slack > 4 * (tolerance - margin) ** 2
        fail[new_offsets[1:-1] - 1] = False  # the last point of a piece and the first of the next: not a segment
        bad = np.flatnonzero(fail)
        if not len(bad):
            return bad, bad
        sel = np.unique(np.searchsorted(new_offsets, bad, side="right") - 1)
        vertex = _ranges(starts[sel], ends[sel])
        piece = np.repeat(sel, ends[sel] - starts[sel] + 1)
    else:
        vertex = _ranges(starts, ends)
        piece = np.repeat(np.arange(len(starts)), ends - starts + 1)
    line_pieces = np.take(pieces, piece)
    local = np.take(arc, vertex) - np.take(start_arc, piece)
    k = np.floor(np.divide(local, np.take(step, piece), out=np.zeros_like(local), where=line_pieces > 0))
    k = np.clip(k.astype(np.int64), 0, np.maximum(line_pieces - 1, 0))
    k += np.take(new_offsets, piece)
    a = np.take(out, k, axis=0)
    ab = np.take(out, np.minimum(k + 1, np.take(new_offsets, piece + 1) - 1), axis=0)
    ab -= a
    rel = np.take(points, vertex, axis=0) - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.divide(np.einsum("ij,ij->i", rel, ab), denom, out=np.zeros(len(rel)), where=denom > 0)
    np.clip(t, 0.0, 1.0, out=t)
    ab *= t[:, None]
    rel -= ab
    far = np.sqrt(np.einsum("ij,ij->i", rel, rel)) > tolerance
    return vertex[far], piece[far]


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenated index ranges [start, end] (inclusive) without a Python loop."""
    counts = ends - starts + 1
    return np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(counts.sum())


def _corners(seg: np.ndarray, seg_len: np.ndarray, spacing: float, tolerance: float) -> np.ndarray:
    """Vertices turning so sharply that a chord of length `spacing` across them would leave the tolerance.

    `seg`, `seg_len`: `_steps` of the points (incoming step of vertex i + 1 is seg[i], its outgoing one seg[i + 1]).
    """
    is_corner = np.zeros(len(seg), dtype=bool)
    if len(seg) < 3:
        return is_corner
    norms = seg_len[:-2] * seg_len[1:-1]
    cos_turn = np.divide(np.einsum("ij,ij->i", seg[:-2], seg[1:-1]), norms, out=np.ones(len(norms)),
                         where=norms > 0)
    max_turn = 2 * np.arcsin(min(1.0, 2 * tolerance / spacing))
    is_corner[1:-1] = cos_turn < np.cos(max_turn)
    return is_corner


def resample_polylines(points: np.ndarray, offsets: np.ndarray, spacing: float,
                       tolerance: float = DEFAULT_TOLERANCE_M) -> tuple[np.ndarray, np.ndarray]:
    """Resample concatenated polylines (float64 points [P,3], offsets [M+1]) to `spacing` metres: new arrays
    (points [P',3], offsets [M+1]), never views of the input.

    Pieces run between break points: polyline ends and sharp corners first; a piece in which the equal spacing
    still moved a source vertex too far is split there and redone (only that piece, not the map). A pass resamples
    its pieces as one concatenated array with its own running arc length. In the first pass that array would be
    the source with every inner break vertex repeated: a repeated vertex adds a zero-length step, which leaves the
    running (sequential) sum unchanged, so the source arrays themselves give the same values without the copy
    (where every polyline has a point and every point is finite; otherwise the copy is made, as in later passes).
    Row gathers use np.take: several times faster than fancy or boolean indexing of an [n,3] array.
    """
    points = np.asarray(points, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    if len(offsets) - 1 < 1:
        return np.zeros((0, 3)), np.zeros(1, dtype=np.int64)
    seg, seg_len = _steps(points)
    breaks = _corners(seg, seg_len, spacing, tolerance)
    breaks[offsets[:-1]] = True
    breaks[offsets[1:] - 1] = True
    starts, ends = _first_pieces(breaks, offsets)
    passes = _ResamplePasses(points, seg, seg_len, breaks, offsets, spacing, tolerance)
    passes.run(starts, ends)
    return passes.joined(offsets)


def _first_pieces(breaks: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start, end) source vertex of every piece between consecutive break points of one polyline, in source
    order; a one-point polyline is one piece of one point."""
    b = np.flatnonzero(breaks)
    line_of_b = np.searchsorted(offsets, b, side="right") - 1  # the (non-empty) polyline of each break
    same = line_of_b[:-1] == line_of_b[1:]
    single = offsets[:-1][np.diff(offsets) == 1]
    starts = np.concatenate([b[:-1][same], single])
    ends = np.concatenate([b[1:][same], single])
    order = np.argsort(starts, kind="stable")
    return starts[order], ends[order]


class _ResamplePasses:
    """The passes of `resample_polylines`: each resamples its pieces, keeps those whose source vertices all stay
    within the tolerance and splits the others at their farthest vertices for the next pass."""

    def __init__(self, points: np.ndarray, seg: np.ndarray, seg_len: np.ndarray, breaks: np.ndarray,
                 offsets: np.ndarray, spacing: float, tolerance: float) -> None:
        self.points, self.seg, self.seg_len, self.breaks = points, seg, seg_len, breaks
        self.spacing, self.tolerance = spacing, tolerance
        # The largest |coordinate| (NaN if any point is NaN), which scales the tolerance test's rounding.
        self.scale = float(np.maximum(points.max(), -points.min())) if len(points) else 0.0
        self.in_place = bool(len(points)) and np.isfinite(self.scale) and bool((np.diff(offsets) > 0).all())
        if self.in_place:  # the first pass's arc: steps between polylines are not segments
            seg_len[offsets[1:-1] - 1] = 0.0
        # Per pass its output; per finished piece its source start, output point count and place in those outputs.
        self.outputs: list[np.ndarray] = []
        self.done_starts: list[np.ndarray] = []
        self.done_counts: list[np.ndarray] = []
        self.done_at: list[np.ndarray] = []
        self.stored = 0

    def _pass_input(self, starts: np.ndarray, ends: np.ndarray) -> tuple:
        """(points, steps, step lengths, source index or None, piece starts, piece ends) of one pass."""
        if self.in_place:
            return self.points, self.seg, self.seg_len, None, starts, ends
        counts = ends - starts + 1
        index = _ranges(starts, ends)
        piece_offsets = np.concatenate([[0], np.cumsum(counts)])
        pts = np.take(self.points, index, axis=0)
        pseg, plen = _steps(pts)
        plen[piece_offsets[1:-1] - 1] = 0.0  # steps between pieces are not segments
        return pts, pseg, plen, index, piece_offsets[:-1], piece_offsets[1:] - 1

    def run(self, starts: np.ndarray, ends: np.ndarray) -> None:
        while len(starts):
            pts, pseg, plen, index, p_starts, p_ends = self._pass_input(starts, ends)
            self.in_place = False
            arc = _arc(plen)
            out, out_offsets, start_arc, step, pieces = _resample_pieces(pts, pseg, plen, arc, p_starts, p_ends,
                                                                         self.spacing)
            far_vertex, far_piece = _far_vertices(pts, arc, p_starts, p_ends, start_arc, step, pieces, out,
                                                  out_offsets, self.tolerance, self.scale)
            self.outputs.append(out)
            if not len(far_vertex):  # every piece done (the common case: in the first pass)
                self.done_starts.append(starts)
                self.done_counts.append(pieces + 1)
                self.done_at.append(out_offsets[:-1] + self.stored)
                return
            if index is not None:
                far_vertex = index[far_vertex]
            redo = np.zeros(len(starts), dtype=bool)
            redo[far_piece] = True
            keep = ~redo
            self.done_starts.append(starts[keep])
            self.done_counts.append(pieces[keep] + 1)
            self.done_at.append(out_offsets[:-1][keep] + self.stored)
            self.stored += len(out)
            self.breaks[far_vertex] = True
            starts, ends = self._split(starts[redo], ends[redo])

    def _split(self, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pieces to redo, split at their break points (the new ones included)."""
        redo_index = _ranges(starts, ends)
        redo_piece = np.repeat(np.arange(len(starts)), ends - starts + 1)
        cut = np.flatnonzero(self.breaks[redo_index])
        same = redo_piece[cut[:-1]] == redo_piece[cut[1:]]
        return redo_index[cut[:-1]][same], redo_index[cut[1:]][same]

    def joined(self, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(points, offsets) of every polyline: its pieces in source order, joined where one ends and the next
        starts (a piece that does not start its polyline repeats its predecessor's end)."""
        starts = np.concatenate(self.done_starts)
        counts = np.concatenate(self.done_counts)
        at = np.concatenate(self.done_at)
        stored_points = self.outputs[0] if len(self.outputs) == 1 else np.concatenate(self.outputs)
        if len(self.outputs) > 1:  # pieces redone in later passes: put every piece back in source order
            order = np.argsort(starts, kind="stable")
            starts, counts, at = starts[order], counts[order], at[order]
        line_of_start = np.searchsorted(offsets, starts, side="right") - 1
        starts_line = offsets[line_of_start] == starts
        per_line = np.bincount(line_of_start, weights=counts - (~starts_line), minlength=len(offsets) - 1)
        new_offsets = np.concatenate([[0], np.cumsum(per_line.astype(np.int64))])
        if len(self.outputs) == 1 and starts_line.all():  # one pass, one piece per polyline: the output as it is
            return stored_points, new_offsets
        return np.take(stored_points, _ranges(at + ~starts_line, at + counts - 1), axis=0), new_offsets
