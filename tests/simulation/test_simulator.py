"""The stochastic transition simulator: statistics against the model, edges, seeding, batching."""

from __future__ import annotations

import numpy as np
import pytest

from chladni_models import PlateModel
from chladni_models.core.task import distance_to_target, progress_reward
from chladni_models.simulation.simulator import Simulator


def constant_model(dx: float, dy: float, sx: float = 0.0, sy: float = 0.0, n_notes: int = 2,
                   grid: int = 11) -> PlateModel:
    """A plate whose every note moves particles by the same (dx, dy) mm (note 1: the opposite)."""
    xs = np.linspace(0.0, 50.0, grid)
    shape = (n_notes, grid, grid)
    sign = np.where(np.arange(n_notes) % 2 == 0, 1.0, -1.0)[:, None, None]
    return PlateModel(xs, xs, np.full(shape, dx) * sign, np.full(shape, dy) * sign, np.full(shape, sx),
                      np.full(shape, sy))


def test_mean_and_spread_at_a_point_match_the_model(reference0):
    sim = Simulator(reference0, seed=3)
    n = 200_000
    for note, point in ((5, (20.3, 31.7)), (30, (41.1, 8.4)), (51, (12.5, 12.5))):
        xy = np.broadcast_to(np.asarray(point, float), (n, 1, 2))
        new, off = sim.step(xy, note)
        assert not off.any()
        disp = new[:, 0].astype(float) - np.asarray(point)
        mean = reference0.displacement(note, np.asarray(point))
        std = reference0.noise_std(note, np.asarray(point))
        # Sampling error of the mean and of the standard deviation, 5 standard errors.
        np.testing.assert_array_less(np.abs(disp.mean(0) - mean), 5 * std / np.sqrt(n) + 1e-5)
        np.testing.assert_array_less(np.abs(disp.std(0) - std), 5 * std / np.sqrt(2 * n))
        # Gaussian: about 68.27 % within one std on each axis.
        inside = (np.abs(disp - mean) <= std).mean(0)
        np.testing.assert_array_less(np.abs(inside - 0.6827), 5 * np.sqrt(0.6827 * 0.3173 / n))
        # Independent axes.
        assert abs(np.corrcoef(disp.T)[0, 1]) < 5 / np.sqrt(n)


def test_fields_match_the_model_bilinear_interpolation(reference0):
    sim = Simulator(reference0, seed=0)
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 50, (40, 7, 2))
    notes = rng.integers(0, reference0.n_notes, 40)
    np.testing.assert_allclose(sim.mean_displacement(xy, notes), reference0.displacement(notes[:, None], xy),
                               atol=2e-5)
    np.testing.assert_allclose(sim.noise_std(xy, notes), reference0.noise_std(notes[:, None], xy), atol=2e-5)


def test_non_uniform_grid_is_resampled(reference0):
    xs = np.concatenate([np.linspace(0, 20, 5), np.linspace(25, 50, 3)])
    model = reference0.resampled(xs, xs)
    sim = Simulator(model, noise="none")
    xy = np.array([[[3.0, 4.0], [22.0, 40.0], [50.0, 0.0]]])
    np.testing.assert_allclose(sim.mean_displacement(xy, 7), model.displacement(7, xy), atol=1e-4)


def test_crossing_an_edge_is_flagged():
    sim = Simulator(constant_model(-1.0, 0.0), noise="none")
    xy = np.array([[[0.5, 25.0], [30.0, 25.0], [1.0, 0.0]]])
    new, off = sim.step(xy, 0)
    np.testing.assert_array_equal(off, [[True, False, False]])
    np.testing.assert_allclose(new[0, 0], [-0.5, 25.0])
    # Note 1 moves by +1 mm in x: a particle at x = 49.5 leaves over the right edge.
    new, off = sim.step(np.array([[[49.5, 10.0], [10.0, 10.0]]]), 1)
    np.testing.assert_array_equal(off, [[True, False]])
    # y edges, on a plate moving down.
    sim = Simulator(constant_model(0.0, 1.0), noise="none")
    _, off = sim.step(np.array([[[25.0, 49.2], [25.0, 0.0]], [[25.0, 48.0], [25.0, 49.0]]]), [0, 0])
    np.testing.assert_array_equal(off, [[True, False], [False, False]])
    _, off = sim.step(np.array([[[25.0, 0.5]]]), 1)
    assert off.all()
    # A particle already off the plate stays flagged.
    _, off = sim.step(np.array([[[-3.0, 25.0], [25.0, 25.0]]]), 0)
    np.testing.assert_array_equal(off, [[True, False]])


def test_cell_without_data_is_flagged():
    model = constant_model(0.1, 0.0, 0.01, 0.01)
    model.fields["dx_mm"][:, 5, 5] = np.nan
    _, off = Simulator(model, seed=0).step(np.array([[[25.1, 25.1], [5.0, 5.0]]]), 0)
    np.testing.assert_array_equal(off, [[True, False]])


def test_same_seed_same_positions_other_seed_others(reference0):
    xy = np.random.default_rng(0).uniform(5, 45, (10, 3, 2))
    notes = np.arange(10)
    a = Simulator(reference0, seed=11)
    b = Simulator(reference0, seed=11)
    c = Simulator(reference0, seed=12)
    for _ in range(3):
        na, _ = a.step(xy, notes)
        nb, _ = b.step(xy, notes)
        nc, _ = c.step(xy, notes)
        np.testing.assert_array_equal(na, nb)
        assert np.abs(na - nc).max() > 1e-4
    b.reseed(11)
    np.testing.assert_array_equal(b.step(xy, notes)[0], Simulator(reference0, seed=11).step(xy, notes)[0])


def test_batches_are_independent_plates_with_one_note_each(reference0):
    sim = Simulator(reference0, noise="none")
    rng = np.random.default_rng(2)
    xy = rng.uniform(5, 45, (3, 4, 5, 2))
    notes = rng.integers(0, 52, (3, 4))
    new, off = sim.step(xy, notes)
    assert new.shape == xy.shape and off.shape == (3, 4, 5)
    for i in range(3):
        for j in range(4):
            one, _ = sim.step(xy[i, j], notes[i, j])
            np.testing.assert_allclose(new[i, j], one)
            np.testing.assert_allclose(one, xy[i, j] + reference0.displacement(notes[i, j], xy[i, j]), atol=3e-5)


def test_residual_noise_is_scaled_by_the_local_std():
    model = constant_model(0.2, 0.0, 0.05, 0.02, n_notes=2)
    pool = np.array([[[1.0, -2.0]], [[3.0, 0.5]]])  # one standardised residual per note
    sim = Simulator(model, noise="residuals", residuals=pool, seed=0)
    new, _ = sim.step(np.array([[[10.0, 10.0]], [[20.0, 20.0]]]), [0, 1])
    np.testing.assert_allclose(new[0, 0], [10.0 + 0.2 + 0.05, 10.0 - 0.04], atol=1e-5)
    np.testing.assert_allclose(new[1, 0], [20.0 - 0.2 + 0.15, 20.0 + 0.01], atol=1e-5)
    with pytest.raises(ValueError, match="residual"):
        Simulator(model, noise="residuals")


def test_bad_arguments_raise():
    sim = Simulator(constant_model(0.1, 0.0))
    with pytest.raises(ValueError, match="out of range"):
        sim.step(np.zeros((1, 2)), 5)
    with pytest.raises(ValueError, match="batch shape"):
        sim.step(np.zeros((3, 1, 2)), [0, 1])
    with pytest.raises(ValueError, match="noise"):
        Simulator(constant_model(0.1, 0.0), noise="laplace")


def test_progress_reward_is_the_projection_towards_the_target():
    before = np.array([[[0.0, 0.0], [10.0, 10.0], [5.0, 5.0]]])
    after = np.array([[[1.0, 1.0], [10.0, 12.0], [6.0, 5.0]]])
    target = np.array([[3.0, 0.0], [10.0, 0.0], [5.0, 5.0]])
    # +1 along x; -2 (moving away along y); 0 for a particle already on its target.
    np.testing.assert_allclose(progress_reward(before, after, target), [1.0 - 2.0 + 0.0])
    np.testing.assert_allclose(distance_to_target(before, target), [[3.0, 10.0, 0.0]])


def test_anisotropic_noise_has_its_per_axis_std():
    model = constant_model(0.3, -0.1, 0.05, 0.02)
    model.fields["std_x_mm"][0, :, 6:] = 0.08  # and varies across the plate
    sim = Simulator(model, seed=5)
    n = 100_000
    for point, std in (((10.0, 10.0), (0.05, 0.02)), ((40.0, 10.0), (0.08, 0.02))):
        new, _ = sim.step(np.broadcast_to(np.asarray(point), (n, 1, 2)), 0)
        disp = new[:, 0].astype(float) - point
        np.testing.assert_allclose(disp.mean(0), [0.3, -0.1], atol=5 * max(std) / np.sqrt(n) + 1e-5)
        np.testing.assert_allclose(disp.std(0), std, rtol=5 / np.sqrt(2 * n))


def test_work_split_in_blocks_gives_the_same_positions(reference0):
    xy = np.random.default_rng(3).uniform(0, 50, (9, 5, 2))
    notes = np.arange(9) * 5
    whole = Simulator(reference0, noise="none")
    split = Simulator(reference0, noise="none")
    split.block_particles = 7  # one plate per block
    np.testing.assert_array_equal(whole.step(xy, notes)[0], split.step(xy, notes)[0])
    np.testing.assert_array_equal(whole.noise_std(xy, notes), split.noise_std(xy, notes))
    noisy = Simulator(reference0, seed=2)
    noisy.block_particles = 12
    new, off = noisy.step(xy, notes)
    assert new.shape == xy.shape and off.shape == (9, 5) and np.isfinite(new).all()


def test_integer_cell_index_path_matches_the_float_path(reference0):
    # Tables of 2**24 rows or more index cells in integer arithmetic; both paths must agree.
    xy = np.random.default_rng(4).uniform(0, 50, (6, 8, 2))
    notes = np.arange(6) * 9
    fast = Simulator(reference0, noise="none")
    wide = Simulator(reference0, noise="none")
    assert fast._float_cells
    wide._float_cells = False
    np.testing.assert_array_equal(fast.step(xy, notes)[0], wide.step(xy, notes)[0])
    shifted = reference0.resampled(np.linspace(2, 48, 24), np.linspace(3, 50, 25))  # grid not at the corner
    np.testing.assert_allclose(Simulator(shifted).mean_displacement(xy, notes),
                               shifted.displacement(notes[:, None], xy), atol=2e-5)
