"""benchmarks/plan_ceiling.py: the ``plan`` learner's planner on exact statistics, and on the DP controller's data."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))

import plan_ceiling  # noqa: E402

from chladni_models.simulation.simulator import Simulator  # noqa: E402


def test_exact_statistics_are_the_models_moves_and_noise_per_note(reference0):
    sim = Simulator(reference0, seed=0)
    exact = plan_ceiling.ExactStatistics(sim, reference0.n_notes)
    xy = np.array([[10.0, 10.0], [25.5, 31.2], [49.9, 0.2], [60.0, 10.0]])        # the last off the plate
    move, spread, risk, plays = exact.statistics(xy)
    assert move.shape == spread.shape == (4, reference0.n_notes, 2) and risk.shape == plays.shape == (4, 52)
    for note in (0, 17, 51):
        expected = sim.mean_displacement(xy[:3, None, :], np.full(3, note))[:, 0]
        np.testing.assert_array_equal(move[:3, note], expected)
        np.testing.assert_array_equal(spread[:3, note], sim.noise_std(xy[:3, None, :], np.full(3, note))[:, 0])
    # Off the plate: no move, certain loss; on it no risk; counts that the greedy plan's pessimism leaves alone.
    assert np.all(risk[3] == 1.0) and np.all(move[3] == 0.0) and np.all(risk[:3] == 0.0) and np.all(plays > 1e8)


class _Shift:
    """A stand-in simulator: every play moves the particle by (+0.5, -0.25) mm and loses none; records its calls."""

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def step(self, xy_mm, notes):
        self.calls.append((np.array(xy_mm), np.array(notes)))
        return xy_mm + np.array([0.5, -0.25]), np.zeros(np.shape(xy_mm)[:-1], bool)


def _task():
    from chladni_models.core.task import Task

    return Task(target_mm=[(40.0, 10.0)], tolerance_mm=1.5, plate_size_mm=(50.0, 50.0), start_mm=[(10.0, 10.0)])


def test_uniform_data_are_plays_from_uniform_positions_in_the_planning_box_with_random_notes():
    from chladni_models import learning

    sim = _Shift()
    fed = plan_ceiling.uniform_learner(_task(), 4, learning.config_from_dict("plan", {}), sim, 3000, seed=4)
    (xy, notes), = sim.calls
    assert xy.shape == (3000, 1, 2) and notes.shape == (3000,)
    lo, hi = fed.lattice.lo, fed.lattice.hi
    assert np.all(xy[:, 0] >= lo) and np.all(xy[:, 0] <= hi)
    # Spread over the whole box, not bunched: every quarter of each axis holds about a quarter of the plays.
    for k in (0, 1):
        quarters = np.histogram(xy[:, 0, k], bins=4, range=(lo[k], hi[k]))[0]
        assert quarters.min() > 0.2 * 3000, quarters
    assert set(np.unique(notes)) == set(range(4))
    assert fed.stats.plays.sum() == 3000
    # The learnt moves are the simulator's where the data are (the ridge shrinks them a little).
    move = fed.stats.statistics(np.array([[20.0, 10.0], [35.0, 6.0]]))[0]
    np.testing.assert_allclose(move, np.broadcast_to([0.5, -0.25], move.shape), atol=0.05)
    # The same seed, the same data; another seed, others.
    again = _Shift()
    plan_ceiling.uniform_learner(_task(), 4, learning.config_from_dict("plan", {}), again, 3000, seed=4)
    np.testing.assert_array_equal(again.calls[0][0], xy)
    other = _Shift()
    plan_ceiling.uniform_learner(_task(), 4, learning.config_from_dict("plan", {}), other, 3000, seed=5)
    assert not np.array_equal(other.calls[0][0], xy)


@pytest.mark.slow
def test_a_ceiling_cell_reports_every_policy_beside_dp(tmp_path, reference0):
    plate = tmp_path / "ref0.parquet"
    reference0.write(plate)
    args = argparse.Namespace(episodes=2, rollouts=2, dp_epsilon=0.3)
    row = plan_ceiling._cell(plate, 0, args, {"lattice_mm": 1.0})
    for key in ("learnt", "exact", "dp_data", "uniform", "dp"):
        success, plays = row[key]
        assert 0.0 <= success <= 1.0 and (np.isnan(plays) or 1 <= plays <= 300), key
    # The true statistics plan as well as the DP controller on this plate, within its rollouts' spread.
    assert row["exact"][0] == 1.0 and row["exact"][1] <= 1.3 * row["dp"][1]
    assert 0.0 <= row["dp_outside_box"] <= 1.0 and row["dp_to_data_mm"] >= 0.0
