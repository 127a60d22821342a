"""Polyline resampling against brute-force geometry (independent of the vectorized implementation)."""

from __future__ import annotations

import numpy as np
import pytest
from reference_geometry import point_to_polyline
from smartpretrain.convert.geometry import resample_polylines


def random_polylines(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    lines = []
    for k in range(count):
        n = int(rng.integers(1, 25))
        steps = rng.uniform(0.05, 4.0, size=n - 1)
        turns = rng.normal(0, 0.3, size=n - 1)
        turns[rng.random(n - 1) < 0.15] += rng.choice([-1, 1]) * np.pi / 2  # sharp corners
        angle = np.cumsum(turns)
        xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(angle), np.sin(angle)], 1) * steps[:, None], 0)])
        z = np.cumsum(np.concatenate([[0], rng.normal(0, 0.05, n - 1)]))
        line = np.column_stack([xy, z]) + rng.uniform(-3000, 3000, size=3) * [1, 1, 0.01]
        if k % 7 == 0 and n > 2:
            line = np.insert(line, 1, line[1], axis=0)  # a repeated vertex
        lines.append(line)
    return lines


@pytest.mark.parametrize("spacing", [0.5, 1.0, 2.0])
def test_resampling_contract_on_random_polylines(spacing):
    rng = np.random.default_rng(int(spacing * 10))
    lines = random_polylines(rng, 60)
    tolerance = 0.05
    points = np.concatenate(lines)
    offsets = np.concatenate([[0], np.cumsum([len(x) for x in lines])])
    out, out_offsets = resample_polylines(points, offsets, spacing, tolerance)
    assert len(out_offsets) == len(lines) + 1
    for i, line in enumerate(lines):
        res = out[out_offsets[i]:out_offsets[i + 1]]
        np.testing.assert_array_equal(res[0], line[0])
        np.testing.assert_array_equal(res[-1], line[-1])
        on_source, arc = point_to_polyline(res, line)
        assert on_source.max() < 1e-6, "resampled points must lie on the source polyline"
        assert np.all(np.diff(arc) >= -1e-9), "resampled points must advance along the source"
        if len(res) > 1:
            gaps = np.linalg.norm(np.diff(res, axis=0), axis=1)
            assert gaps.max() <= spacing + 1e-9
        source_to_res, _ = point_to_polyline(line, res)
        assert source_to_res.max() <= tolerance + 1e-9, f"polyline {i} deviates {source_to_res.max():.3f} m"


def test_straight_line_is_equally_spaced_at_no_more_than_spacing():
    line = np.array([[0.0, 0.0, 0.0], [10.3, 0.0, 0.0]])
    out, offsets = resample_polylines(line, np.array([0, 2]), 1.0)
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert len(out) == 12  # ceil(10.3) = 11 pieces
    np.testing.assert_allclose(gaps, 10.3 / 11)


def test_sharp_corner_is_kept_and_single_points_survive():
    corner = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [10.0, 10.0, 0.0]])
    single = np.array([[5.0, 5.0, 1.0]])
    points = np.concatenate([corner, single])
    out, offsets = resample_polylines(points, np.array([0, 3, 4]), 1.0)
    res = out[offsets[0]:offsets[1]]
    assert len(res) == 21
    assert any(np.allclose(p, [10.0, 0.0, 0.0]) for p in res), "the 90 degree corner must be a point"
    np.testing.assert_array_equal(out[offsets[1]:offsets[2]], single)


def test_coarse_tolerance_cuts_corners_fine_tolerance_does_not():
    arc = np.linspace(0, np.pi / 2, 40)
    curve = np.column_stack([5 * np.cos(arc), 5 * np.sin(arc), np.zeros_like(arc)])  # radius 5 m
    coarse, _ = resample_polylines(curve, np.array([0, len(curve)]), 2.0, tolerance=1.0)
    fine, _ = resample_polylines(curve, np.array([0, len(curve)]), 2.0, tolerance=0.01)
    assert point_to_polyline(curve, coarse)[0].max() > 0.01
    assert point_to_polyline(curve, fine)[0].max() <= 0.01 + 1e-9
    assert len(fine) > len(coarse)


def _arcs(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Circular arcs with radii around the one at which equal spacing just leaves the tolerance (redo passes)."""
    lines = []
    for _ in range(count):
        radius, n, step = rng.uniform(0.5, 6.0), int(rng.integers(3, 60)), rng.uniform(0.1, 1.0)
        turn = np.cumsum(np.full(n, step / radius)) * rng.choice([-1, 1])
        line = np.stack([radius * np.cos(turn), radius * np.sin(turn), rng.normal(0, 0.001, n)], 1)
        lines.append(line + rng.uniform(-1, 1, 3) * rng.choice([1e2, 1e4, 1e6]))
    return lines


@pytest.mark.parametrize("spacing,tolerance", [(0.5, 0.01), (1.0, 0.05), (2.0, 0.05), (2.0, 0.3)])
def test_first_pass_shortcuts_change_no_value(spacing, tolerance):
    """The first pass on the source arrays and the bound that skips most exact vertex deviations give the same
    bits as the gathered copy with every deviation computed, which is what a non-finite point forces: a NaN
    single-point polyline appended at the end leaves every other polyline's arc (and output) as it was."""
    rng = np.random.default_rng(int(spacing * 100 + tolerance * 1000))
    lines = _arcs(rng, 40) + random_polylines(rng, 40)
    rng.shuffle(lines)
    points = np.concatenate(lines)
    offsets = np.concatenate([[0], np.cumsum([len(x) for x in lines])])
    out, out_offsets = resample_polylines(points, offsets, spacing, tolerance)
    slow, slow_offsets = resample_polylines(np.concatenate([points, [[np.nan] * 3]]),
                                            np.append(offsets, offsets[-1] + 1), spacing, tolerance)
    assert np.array_equal(slow_offsets[:-1], out_offsets) and slow_offsets[-1] == len(out) + 1
    assert np.array_equal(slow[:-1].view(np.uint64), out.view(np.uint64))
    assert np.isnan(slow[-1]).all()
    source_to_res = max(point_to_polyline(line, out[out_offsets[i]:out_offsets[i + 1]])[0].max()
                        for i, line in enumerate(lines))
    assert source_to_res <= tolerance + 1e-9
