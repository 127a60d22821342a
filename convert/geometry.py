"""Polyline resampling to a fixed spacing, vectorized over all polylines of a scenario.

Contract (SCHEMA.md, "Map"): every output point lies on the source polyline; both end points are kept; between
kept source vertices the points are equally spaced along the arc, never more than `spacing` apart; a source vertex
is kept as well wherever dropping it would move the polyline by more than `tolerance` (sharp corners of
crosswalks and drivable areas), so the resampled shape stays within `tolerance` of the source.
"""

from __future__ import annotations

import numpy as np

DEFAULT_TOLERANCE_M = 0.05


def _resample_uniform(points: np.ndarray, offsets: np.ndarray, spacing: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Equal arc-length resampling of each polyline: points, offsets, worst deviation per line and per vertex."""
    num_lines = len(offsets) - 1
    seg = np.diff(points, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    seg_len[offsets[1:-1] - 1] = 0.0  # steps between polylines are not segments
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])  # global running arc length
    start_arc = arc[offsets[:-1]]
    length = arc[offsets[1:] - 1] - start_arc
    pieces = np.maximum(np.ceil(length / spacing - 1e-9), 1).astype(np.int64)
    pieces[length <= 0] = 0  # a single point (or a degenerate polyline) stays one point
    counts = pieces + 1
    new_offsets = np.concatenate([[0], np.cumsum(counts)])
    line_of = np.repeat(np.arange(num_lines), counts)
    j = np.arange(new_offsets[-1]) - new_offsets[line_of]
    step = np.divide(length, pieces, out=np.zeros_like(length), where=pieces > 0)
    target = start_arc[line_of] + j * step[line_of]
    # The segment containing each target, searched only inside the target's own polyline.
    seg_index = np.searchsorted(arc, target, side="right") - 1
    seg_index = np.clip(seg_index, offsets[line_of], np.maximum(offsets[line_of + 1] - 2, offsets[line_of]))
    seg_len_at = seg_len[np.minimum(seg_index, len(seg_len) - 1)] if len(seg_len) else np.zeros(len(seg_index))
    frac = np.divide(target - arc[seg_index], seg_len_at, out=np.zeros_like(target), where=seg_len_at > 0)
    frac = np.clip(frac, 0.0, 1.0)
    nxt = np.minimum(seg_index + 1, len(points) - 1)
    out = points[seg_index] + frac[:, None] * (points[nxt] - points[seg_index])
    last = new_offsets[1:] - 1
    out[last] = points[offsets[1:] - 1]  # end points exactly, not up to rounding
    out[new_offsets[:-1]] = points[offsets[:-1]]
    deviation, vertex_deviation = _vertex_deviation(points, offsets, arc, start_arc, step, pieces, out,
                                                    new_offsets)
    return out, new_offsets, deviation, vertex_deviation


def _vertex_deviation(points: np.ndarray, offsets: np.ndarray, arc: np.ndarray, start_arc: np.ndarray,
                      step: np.ndarray, pieces: np.ndarray, out: np.ndarray, new_offsets: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per polyline: the largest distance of a source vertex from the resampled polyline segment spanning it."""
    num_lines = len(offsets) - 1
    line_of = np.repeat(np.arange(num_lines), np.diff(offsets))
    has_pieces = pieces[line_of] > 0
    local = arc - start_arc[line_of]
    k = np.floor(np.divide(local, step[line_of], out=np.zeros_like(local), where=has_pieces)).astype(np.int64)
    k = np.clip(k, 0, np.maximum(pieces[line_of] - 1, 0))
    a = out[new_offsets[line_of] + k]
    b = out[np.minimum(new_offsets[line_of] + k + 1, new_offsets[line_of + 1] - 1)]
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.divide(np.einsum("ij,ij->i", points - a, ab), denom, out=np.zeros(len(points)),
                          where=denom > 0), 0.0, 1.0)
    dist = np.linalg.norm(points - (a + t[:, None] * ab), axis=1)
    worst = np.zeros(num_lines)
    np.maximum.at(worst, line_of, dist)
    return worst, dist


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenated index ranges [start, end] (inclusive) without a Python loop."""
    counts = ends - starts + 1
    return np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(counts.sum())


def _corners(points: np.ndarray, offsets: np.ndarray, spacing: float, tolerance: float) -> np.ndarray:
    """Vertices turning so sharply that a chord of length `spacing` across them would leave the tolerance."""
    is_corner = np.zeros(len(points), dtype=bool)
    if len(points) < 3:
        return is_corner
    incoming = points[1:-1] - points[:-2]
    outgoing = points[2:] - points[1:-1]
    norms = np.linalg.norm(incoming, axis=1) * np.linalg.norm(outgoing, axis=1)
    cos_turn = np.divide(np.einsum("ij,ij->i", incoming, outgoing), norms, out=np.ones(len(norms)),
                         where=norms > 0)
    max_turn = 2 * np.arcsin(min(1.0, 2 * tolerance / spacing))
    is_corner[1:-1] = cos_turn < np.cos(max_turn)
    return is_corner


def resample_polylines(points: np.ndarray, offsets: np.ndarray, spacing: float,
                       tolerance: float = DEFAULT_TOLERANCE_M) -> tuple[np.ndarray, np.ndarray]:
    """Resample concatenated polylines (float64 points [P,3], offsets [M+1]) to `spacing` metres."""
    points = np.asarray(points, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    num_lines = len(offsets) - 1
    if num_lines < 1:
        return np.zeros((0, 3)), np.zeros(1, dtype=np.int64)
    line_of = np.repeat(np.arange(num_lines), np.diff(offsets))
    # Pieces run between break points: polyline ends, sharp corners, and (after a pass) any vertex that the
    # equal spacing moved farther than the tolerance. Each extra pass only adds break points.
    breaks = _corners(points, offsets, spacing, tolerance)
    breaks[offsets[:-1]] = True
    breaks[offsets[1:] - 1] = True
    single = offsets[:-1][np.diff(offsets) == 1]
    while True:
        b = np.flatnonzero(breaks)
        same = line_of[b[:-1]] == line_of[b[1:]]
        starts = np.concatenate([b[:-1][same], single])
        ends = np.concatenate([b[1:][same], single])
        order = np.argsort(starts, kind="stable")
        starts, ends = starts[order], ends[order]
        index = _ranges(starts, ends)
        piece_offsets = np.concatenate([[0], np.cumsum(ends - starts + 1)])
        out, out_offsets, piece_dev, vertex_dev = _resample_uniform(points[index], piece_offsets, spacing)
        far = vertex_dev > tolerance
        if not far.any():
            break
        breaks[index[far]] = True
    # Join the pieces of each polyline: a piece that does not start its polyline repeats its predecessor's end.
    starts_line = breaks[starts] & np.isin(starts, offsets[:-1])
    keep = np.ones(len(out), dtype=bool)
    keep[out_offsets[:-1][~starts_line]] = False
    piece_line = line_of[starts]
    counts = np.bincount(piece_line, weights=np.diff(out_offsets) - (~starts_line), minlength=num_lines)
    return out[keep], np.concatenate([[0], np.cumsum(counts.astype(np.int64))])


def max_deviation(source: np.ndarray, resampled: np.ndarray) -> float:
    """Symmetric Hausdorff-style distance between two polylines (points to segments), for tests and checks."""

    def one_way(pts: np.ndarray, line: np.ndarray) -> float:
        if len(line) == 1:
            return float(np.linalg.norm(pts - line[0], axis=1).max())
        a, b = line[:-1], line[1:]
        ab = b - a
        denom = np.maximum((ab * ab).sum(-1), 1e-18)
        t = np.clip(((pts[:, None, :] - a[None]) * ab[None]).sum(-1) / denom[None], 0, 1)
        proj = a[None] + t[..., None] * ab[None]
        return float(np.linalg.norm(pts[:, None, :] - proj, axis=-1).min(axis=1).max())

    return max(one_way(source, resampled), one_way(resampled, source))
