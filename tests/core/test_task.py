"""The episode rules (chladni_models.core.task), the one home every episode loop takes them from: arrival, loss,
the reward, keep-last-known, start draws, the summary, the task's checks and the protocol's defaults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chladni_models.core import task as rules
from chladni_models.core.task import (
    Task,
    draw_starts,
    ended_lost,
    episode_end,
    keep_last_known,
    progress_reward,
    reached,
    summarise,
)

TARGET = np.array([[30.0, 25.0], [10.0, 40.0]])


def test_arrival_needs_every_particle_within_tolerance_and_loss_any_particle_off_the_plate():
    xy = np.array([[[30.5, 25.0], [10.0, 41.0]],        # both within 1.5 mm
                   [[30.5, 25.0], [10.0, 42.0]],        # the second 2 mm away
                   [[30.0, 25.0], [10.0, 40.0]]])       # both on target, but one is off the plate
    assert reached(xy, TARGET, 1.5).tolist() == [True, False, True]
    off = np.array([[False, False], [False, False], [True, False]])
    arrived, lost = episode_end(xy, off, TARGET, 1.5)
    assert arrived.tolist() == [True, False, False] and lost.tolist() == [False, False, True]


def test_a_recorded_episode_s_loss_is_an_end_without_arrival():
    terminal = np.array([True, True, False])
    nxt = np.array([[[30.0, 25.0], [10.0, 40.0]], [[5.0, 5.0], [10.0, 40.0]], [[5.0, 5.0], [5.0, 5.0]]])
    goal = np.broadcast_to(TARGET, nxt.shape)
    assert ended_lost(terminal, nxt, goal, 1.5).tolist() == [False, True, False]


def test_the_reward_is_the_summed_progress_along_the_way_to_each_target():
    before = np.array([[20.0, 25.0], [10.0, 30.0]])
    after = np.array([[21.0, 26.0], [10.0, 29.5]])      # +1 mm towards the first target, 0.5 mm away from the second
    assert progress_reward(before, after, TARGET) == pytest.approx(1.0 - 0.5)
    # A particle exactly on its target contributes nothing, whatever it does.
    assert progress_reward(TARGET, TARGET + 3.0, TARGET) == 0.0


def test_a_particle_without_a_position_keeps_its_last_known_one():
    before = np.array([[1.0, 2.0], [3.0, 4.0]])
    after = np.array([[1.5, 2.5], [np.nan, np.nan]])
    np.testing.assert_array_equal(keep_last_known(before, after), [[1.5, 2.5], [3.0, 4.0]])


def test_start_draws_by_mode_never_start_on_the_target():
    rng = np.random.default_rng(0)
    start = np.array([[10.0, 10.0]])
    target = np.array([[40.0, 20.0]])
    np.testing.assert_array_equal(draw_starts(rng, "fixed", start, target, 1.5, (50.0, 50.0)), start)
    box = draw_starts(rng, "box", start, target, 1.5, (50.0, 50.0), n=500)
    assert box.shape == (500, 1, 2) and (box >= [10.0, 10.0]).all() and (box <= [40.0, 20.0]).all()
    assert not reached(box, target, 1.5).any()
    anywhere = draw_starts(rng, "uniform", None, target, 1.5, (50.0, 50.0), n=500)
    assert (anywhere >= 0).all() and (anywhere <= 50).all() and anywhere[..., 1].max() > 20.0
    with pytest.raises(ValueError):
        draw_starts(rng, "nowhere", start, target, 1.5, (50.0, 50.0))


def test_the_summary_of_episodes_counts_successes_losses_and_plays_of_the_successes():
    s = summarise([True, True, False, False], [False, False, True, False], [10, 20, 5, 300], [1.0, 2.0, 3.0, 4.0],
                  300)
    assert (s.success_rate, s.lost_rate, s.timeout_rate) == (0.5, 0.25, 0.25)
    assert s.median_plays == 15.0 and s.max_plays == 300 and s.return_60 == pytest.approx(2.5)
    none = summarise([False], [True], [3], [0.0], 300)
    assert none.success_rate == 0.0 and math.isnan(none.median_plays)


def test_a_task_checks_itself_and_round_trips_through_json():
    task = Task(TARGET, 1.5, (50.0, 50.0), np.array([[10.0, 10.0], [40.0, 40.0]]))
    assert task.check() is task and task.n_particles == 2
    again = Task.from_dict(task.to_dict())
    np.testing.assert_array_equal(again.start_mm, task.start_mm)
    assert again.to_dict() == task.to_dict()
    with pytest.raises(ValueError, match="tolerance"):
        Task(TARGET, 0.0, (50.0, 50.0)).check()
    with pytest.raises(ValueError):
        Task(np.array([[60.0, 25.0]]), 1.5, (50.0, 50.0)).check()


def test_the_protocol_s_defaults_are_defined_here_and_are_the_run_spec_s():
    from chladni_models.runs.spec import RunSpec

    assert (rules.TOLERANCE_MM, rules.TRAIN_MAX_PLAYS, rules.EVAL_MAX_PLAYS) == (1.5, 110, 300)
    assert (RunSpec.tolerance_mm, RunSpec.max_plays, RunSpec.eval_max_plays) == (1.5, 110, 300)
    assert (RunSpec.start_mode, RunSpec.eval_every, RunSpec.eval_rollouts) == \
        (rules.TRAIN_START_MODE, rules.EVAL_EVERY, rules.EVAL_ROLLOUTS) == ("box", 5, 10)
    assert rules.TRAIN_START_MODE in rules.START_MODES and rules.RIG_LOST_PLAYS >= 1
