"""The pieces of the geometry detector that were made fast: they must give what the plain versions give.

The greedy non-maximum suppression in rounds against a loop over the pairs, the ray sampling (OpenCV's remap of
the stacked patches) against numpy's bilinear interpolation, and the mass of a candidate on an empty gap.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from chladni_models.tracking.geometry import _mass_size, _suppress
from chladni_models.tracking.rings import RingRefiner, _row_median, profile_radii


def _greedy(x: np.ndarray, y: np.ndarray, value: np.ndarray, radius: float) -> np.ndarray:
    """The definition: from the largest value down, keep a point unless a kept point lies within ``radius``."""
    keep = np.zeros(len(x), bool)
    tree = cKDTree(np.column_stack([x, y]))
    for i in np.argsort(-value, kind="stable"):
        near = tree.query_ball_point([x[i], y[i]], radius)
        keep[i] = not keep[[j for j in near if j != i]].any()
    return keep


@pytest.mark.parametrize("seed", range(6))
def test_suppression_is_the_greedy_one(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 400))
    x, y = rng.uniform(0, 60, n), rng.uniform(0, 60, n)
    # Ties too: the order among equal values is the order of the points.
    value = np.round(rng.random(n), 1) if seed % 2 else rng.random(n)
    radius = float(rng.uniform(1.0, 6.0))
    np.testing.assert_array_equal(_suppress(x, y, value, radius), _greedy(x, y, value, radius))


def test_a_chain_of_side_lobes_keeps_every_other_point():
    """Points one radius apart with falling values: the first is kept, drops the second, which then no longer drops
    the third (a maximum filter would drop all but the first)."""
    x = np.arange(7, dtype=float) * 0.9
    keep = _suppress(x, np.zeros(7), 10.0 - np.arange(7), 1.0)
    np.testing.assert_array_equal(keep, [True, False, True, False, True, False, True])


def _bilinear(patches: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """numpy's bilinear interpolation of each patch at its own points (n, ...)."""
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    b = np.arange(len(patches)).reshape((-1,) + (1,) * (x.ndim - 1))
    v = patches.astype(float)
    return ((v[b, y0, x0] * (1 - fx) + v[b, y0, x0 + 1] * fx) * (1 - fy)
            + (v[b, y0 + 1, x0] * (1 - fx) + v[b, y0 + 1, x0 + 1] * fx) * fy)


def test_ray_samples_are_bilinear_and_stay_in_their_patch():
    rng = np.random.default_rng(3)
    refiner = RingRefiner(np.exp(-0.5 * ((profile_radii(8.0) - 3.0) / 0.8) ** 2), 8.0)  # a ring of radius 3 px
    side = 2 * refiner.big_half + 1
    patches = rng.uniform(0, 200, (9, side, side)).astype(np.float32)
    cx, cy = rng.uniform(-2, 2, 9), rng.uniform(-2, 2, 9)
    rows = np.array([0, 2, 3, 8])
    got = refiner._sample(patches, cx[rows], cy[rows], refiner.r, rows)
    half = side // 2
    x = half + cx[rows, None, None] + refiner.cos[None, :, None] * refiner.r[None, None, :]
    y = half + cy[rows, None, None] + refiner.sin[None, :, None] * refiner.r[None, None, :]
    want = _bilinear(patches[rows], x, y)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-3)  # grey levels, from float32 coordinates
    # A centre at the patch's edge: the samples are clipped into the patch, not read from the next one.
    edge = refiner._sample(patches, np.array([2.0]), np.array([2.0]), refiner.r_all, np.array([4]))
    assert np.isfinite(edge).all()
    assert edge.min() >= patches[4].min() and edge.max() <= patches[4].max()


def test_ray_samples_of_more_balls_than_one_remap_takes():
    """OpenCV's remap takes fewer than 32,767 rows: a frame of 2,000 balls (a calibration's candidates, a crowded
    plate) is sampled in chunks, giving the samples one call gives for each ball."""
    rng = np.random.default_rng(4)
    refiner = RingRefiner(np.exp(-0.5 * ((profile_radii(6.0) - 2.2) / 0.6) ** 2), 6.0)
    side = 2 * refiner.big_half + 1
    n = 2000
    assert n * side > 32_767
    patches = rng.uniform(0, 200, (n, side, side)).astype(np.float32)
    cx, cy = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    half = side // 2

    def want(rows: np.ndarray) -> np.ndarray:
        x = half + cx[rows, None, None] + refiner.cos[None, :, None] * refiner.r[None, None, :]
        y = half + cy[rows, None, None] + refiner.sin[None, :, None] * refiner.r[None, None, :]
        return _bilinear(patches[rows], x, y)

    # Grey levels of noise patches (gradients up to 200 per px): a ball's rows sit up to 32,766 rows down the
    # stacked image, where float32 coordinates are 2^-9 px apart.
    np.testing.assert_allclose(refiner._sample(patches, cx, cy, refiner.r), want(np.arange(n)), rtol=0, atol=0.5)
    sub = np.arange(0, n, 3)
    np.testing.assert_allclose(refiner._sample(patches, cx[sub], cy[sub], refiner.r, sub), want(sub), rtol=0,
                               atol=0.5)


def test_row_median_is_numpys():
    rng = np.random.default_rng(0)
    for k in (23, 24):
        x = rng.normal(size=(50, k))
        np.testing.assert_allclose(_row_median(x), np.median(x, axis=1))


def test_mass_of_an_empty_gap_is_zero_not_nan():
    """The flattened frame dips below zero in a dark gap: no negative mass, no NaN size."""
    patches = np.full((2, 15, 15), -0.5, np.float32)
    patches[1, 5:10, 5:10] = 30.0
    mass, size = _mass_size(patches, np.zeros(2), np.zeros(2), 4.0)
    assert mass[0] == pytest.approx(0.0, abs=1e-9) and np.isfinite(size).all()
    assert mass[1] > 0 and 0 < size[1] < 4
