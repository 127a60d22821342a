"""Polyline resampling to a fixed spacing, vectorized over all polylines of a scenario.

Contract (SCHEMA.md, "Map"): every output point lies on the source polyline; both end points are kept; between
kept source vertices the points are equally spaced along the arc, never more than `spacing` apart; a source vertex
is kept as well wherever dropping it would move the polyline by more than `tolerance` (sharp corners of
crosswalks and drivable areas), so the resampled shape stays within `tolerance` of the source.
"""

from __future__ import annotations

import numpy as np

DEFAULT_TOLERANCE_M = 0.05


def _row_norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm of each row; einsum is several times faster than np.linalg.norm(axis=1) here."""
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def _resample_uniform(points: np.ndarray, offsets: np.ndarray, spacing: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Equal arc-length resampling of each polyline: points, offsets, and each source vertex's deviation.

    Gathers use np.take and arithmetic is in place: on maps of ~10k points numpy's per-call overhead, not the
    arithmetic, is the cost.
    """
    num_lines = len(offsets) - 1
    seg = np.diff(points, axis=0)
    seg_len = _row_norm(seg)
    seg_len[offsets[1:-1] - 1] = 0.0  # steps between polylines are not segments
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])  # global running arc length
    start_arc = arc[offsets[:-1]]
    length = arc[offsets[1:] - 1] - start_arc
    pieces = np.maximum(np.ceil(length / spacing - 1e-9), 1).astype(np.int64)
    pieces[length <= 0] = 0  # a single point (or a degenerate polyline) stays one point
    counts = pieces + 1
    new_offsets = np.concatenate([[0], np.cumsum(counts)])
    line_of = np.repeat(np.arange(num_lines), counts)
    step = np.divide(length, pieces, out=np.zeros_like(length), where=pieces > 0)
    target = np.arange(new_offsets[-1], dtype=np.float64)
    target -= np.take(new_offsets, line_of)
    target *= np.take(step, line_of)
    target += np.take(start_arc, line_of)
    # The segment containing each target, kept inside the target's own polyline.
    first = np.take(offsets, line_of)
    seg_index = np.searchsorted(arc, target, side="right") - 1
    np.clip(seg_index, first, np.maximum(np.take(offsets, line_of + 1) - 2, first), out=seg_index)
    seg_len_at = np.take(seg_len, np.minimum(seg_index, len(seg_len) - 1)) if len(seg_len) else np.zeros(len(target))
    frac = np.divide(target - np.take(arc, seg_index), seg_len_at, out=np.zeros_like(target), where=seg_len_at > 0)
    np.clip(frac, 0.0, 1.0, out=frac)
    out = np.take(points, seg_index, axis=0)
    delta = np.take(points, np.minimum(seg_index + 1, len(points) - 1), axis=0)
    delta -= out
    delta *= frac[:, None]
    out += delta
    out[new_offsets[1:] - 1] = points[offsets[1:] - 1]  # end points exactly, not up to rounding
    out[new_offsets[:-1]] = points[offsets[:-1]]
    return out, new_offsets, _vertex_deviation(points, offsets, arc, start_arc, step, pieces, out, new_offsets)


def _vertex_deviation(points: np.ndarray, offsets: np.ndarray, arc: np.ndarray, start_arc: np.ndarray,
                      step: np.ndarray, pieces: np.ndarray, out: np.ndarray, new_offsets: np.ndarray) -> np.ndarray:
    """Distance of each source vertex from the resampled segment spanning its arc position."""
    line_of = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    line_pieces = np.take(pieces, line_of)
    local = arc - np.take(start_arc, line_of)
    k = np.floor(np.divide(local, np.take(step, line_of), out=np.zeros_like(local), where=line_pieces > 0))
    k = np.clip(k.astype(np.int64), 0, np.maximum(line_pieces - 1, 0))
    k += np.take(new_offsets, line_of)
    a = np.take(out, k, axis=0)
    ab = np.take(out, np.minimum(k + 1, np.take(new_offsets, line_of + 1) - 1), axis=0)
    ab -= a
    rel = points - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.divide(np.einsum("ij,ij->i", rel, ab), denom, out=np.zeros(len(points)), where=denom > 0)
    np.clip(t, 0.0, 1.0, out=t)
    ab *= t[:, None]
    rel -= ab
    return np.sqrt(np.einsum("ij,ij->i", rel, rel))


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenated index ranges [start, end] (inclusive) without a Python loop."""
    counts = ends - starts + 1
    return np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(counts.sum())


def _corners(points: np.ndarray, offsets: np.ndarray, spacing: float, tolerance: float) -> np.ndarray:
    """Vertices turning so sharply that a chord of length `spacing` across them would leave the tolerance."""
    is_corner = np.zeros(len(points), dtype=bool)
    if len(points) < 3:
        return is_corner
    seg = np.diff(points, axis=0)  # incoming segment of vertex i + 1 is seg[i], its outgoing one seg[i + 1]
    seg_len = _row_norm(seg)
    norms = seg_len[:-1] * seg_len[1:]
    cos_turn = np.divide(np.einsum("ij,ij->i", seg[:-1], seg[1:]), norms, out=np.ones(len(norms)), where=norms > 0)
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
    # Pieces run between break points: polyline ends and sharp corners first; a piece in which the equal
    # spacing still moved a source vertex too far is split there and redone (only that piece, not the map).
    breaks = _corners(points, offsets, spacing, tolerance)
    breaks[offsets[:-1]] = True
    breaks[offsets[1:] - 1] = True
    b = np.flatnonzero(breaks)
    same = line_of[b[:-1]] == line_of[b[1:]]
    single = offsets[:-1][np.diff(offsets) == 1]
    starts = np.concatenate([b[:-1][same], single])
    ends = np.concatenate([b[1:][same], single])
    order = np.argsort(starts, kind="stable")
    starts, ends = starts[order], ends[order]
    done_starts, done_counts, done_points = [], [], []
    while len(starts):
        counts = ends - starts + 1
        index = _ranges(starts, ends)
        piece_offsets = np.concatenate([[0], np.cumsum(counts)])
        out, out_offsets, vertex_dev = _resample_uniform(np.take(points, index, axis=0), piece_offsets, spacing)
        far = vertex_dev > tolerance
        if not done_points and not far.any():  # the common case: one pass, pieces already in order
            done_starts, done_counts, done_points = [starts], [np.diff(out_offsets)], [out]
            break
        piece_of = np.repeat(np.arange(len(counts)), counts)
        redo = np.zeros(len(counts), dtype=bool)
        redo[piece_of[far]] = True
        keep = ~redo
        done_starts.append(starts[keep])
        done_counts.append(np.diff(out_offsets)[keep])
        done_points.append(out[_ranges(out_offsets[:-1][keep], out_offsets[1:][keep] - 1)])
        breaks[index[far]] = True
        cut = np.flatnonzero(redo[piece_of] & breaks[index])
        same = piece_of[cut[:-1]] == piece_of[cut[1:]]
        starts, ends = index[cut[:-1]][same], index[cut[1:]][same]
    starts = np.concatenate(done_starts)
    counts = np.concatenate(done_counts)
    out = np.concatenate(done_points)
    if len(done_points) > 1:  # pieces redone in later passes: put every piece back in source order
        order = np.argsort(starts, kind="stable")
        stored_offsets = np.concatenate([[0], np.cumsum(counts)])
        out = out[_ranges(stored_offsets[:-1][order], stored_offsets[1:][order] - 1)]
        starts, counts = starts[order], counts[order]
    # Join the pieces of each polyline: a piece that does not start its polyline repeats its predecessor's end.
    is_line_start = np.zeros(len(points), dtype=bool)
    is_line_start[offsets[:-1]] = True
    starts_line = is_line_start[starts]
    keep = np.ones(len(out), dtype=bool)
    keep[np.concatenate([[0], np.cumsum(counts)[:-1]])[~starts_line]] = False
    per_line = np.bincount(line_of[starts], weights=counts - (~starts_line), minlength=num_lines)
    return out[keep], np.concatenate([[0], np.cumsum(per_line.astype(np.int64))])
