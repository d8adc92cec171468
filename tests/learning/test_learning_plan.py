"""The planning learner (``--algo plan``): value iteration on the learnt statistics, optimism instead of a fixed
epsilon, the box it plans in, several particles, checkpoints and resume, the registry and the CLI."""

from __future__ import annotations

import io

import gymnasium
import numpy as np
import pytest
import torch

from chladni_models import learning
from chladni_models.core.episodes import evaluate
from chladni_models.core.task import Task
from chladni_models.learning import Lattice, PlanConfig, PlanLearner, Transitions

torch.set_num_threads(1)

FAST = {"lattice_mm": 1.0, "plan_max_updates": 50}
TASK = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
#: Notes 0-3 of the toy plate move 0.5 mm right, left, down, up (+- 0.05 mm); notes 4-7 do not move.
MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [0, 0], [0, 0], [0, 0], [0, 0]], float) * 0.5


class DriftPlate(gymnasium.Env):
    """A plate-free toy environment of P particles with the moves of :data:`MOVES` (rewards and ends as in
    chladni/PlateManipulation-v0: progress reward, success when every particle arrived, loss off the plate)."""

    def __init__(self, start, target, tolerance_mm=1.5, max_plays=80, box=True):
        self.start, self.target = np.asarray(start, float), np.asarray(target, float)
        self.tolerance_mm, self.max_plays, self.box = tolerance_mm, max_plays, box
        p = len(self.start)
        self.observation_space = gymnasium.spaces.Box(0.0, 50.0, shape=(p, 2), dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(len(MOVES))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        lo, hi = np.minimum(self.start, self.target), np.maximum(self.start, self.target)
        self.xy = self.np_random.uniform(lo, hi) if self.box else self.start.copy()
        self.t = 0
        return self.xy.astype(np.float32), {}

    def step(self, action):
        new = self.xy + MOVES[int(action)] + 0.05 * self.np_random.standard_normal(self.xy.shape)
        to = self.target - self.xy
        reward = float((((new - self.xy) * to).sum(1) / np.maximum(np.linalg.norm(to, axis=1), 1e-12)).sum())
        self.xy, self.t = new, self.t + 1
        off = bool(np.any((new < 0) | (new > 50)))
        success = bool(np.all(np.linalg.norm(new - self.target, axis=1) <= self.tolerance_mm)) and not off
        terminated = success or off
        return (np.clip(new, 0, 50).astype(np.float32), reward, terminated,
                not terminated and self.t >= self.max_plays, {})


def _uniform_plays(task, n=3000, seed=0, margin_mm=6.0, x_max_mm=None):
    """Transitions of random notes at random positions of the box of ``task`` (``margin_mm``; up to ``x_max_mm``
    if given) on the toy plate."""
    rng = np.random.default_rng(seed)
    lo, hi = task.box(margin_mm)
    hi = hi.max(0) if x_max_mm is None else np.array([x_max_mm, hi.max(0)[1]])
    xy = rng.uniform(lo.min(0), hi, (n, 1, 2))
    a = rng.integers(0, len(MOVES), n)
    nxt = xy + MOVES[a][:, None] + 0.05 * rng.standard_normal((n, 1, 2))
    goal = np.broadcast_to(task.target_mm, (n, 1, 2)).copy()
    return Transitions(xy, a, np.zeros(n), nxt, np.zeros(n, bool), np.zeros(n, bool), goal)


def test_lattice_interpolates_bilinearly_and_says_what_lies_outside_its_box():
    lat = Lattice(np.array([2.0, 4.0]), np.array([10.0, 8.0]), 0.5)
    assert lat.shape == (9, 17) and lat.size == 153
    value = 3.0 * lat.nodes[:, 0] - 2.0 * lat.nodes[:, 1]                  # linear: interpolation is exact
    xy = np.array([[2.2, 4.1], [7.77, 5.55], [10.0, 8.0]])
    np.testing.assert_allclose(lat.interpolate(value, xy), 3.0 * xy[:, 0] - 2.0 * xy[:, 1])
    np.testing.assert_allclose(lat.gradient(value), np.broadcast_to([3.0, -2.0], (153, 2)), atol=1e-12)
    np.testing.assert_allclose(lat.outside_mm(np.vstack([xy, [[1.0, 5.0], [13.0, 12.0]]])), [0, 0, 0, 1.0, 5.0])
    # Beyond the box: the value of the nearest point of the box.
    assert lat.interpolate(value, np.array([[11.0, 5.0]]))[0] == pytest.approx(3.0 * 10.0 - 2.0 * 5.0)


def test_the_plan_learns_the_moves_and_their_spread_and_the_value_is_the_plays_to_go():
    # Without the greedy policy's pessimism its values are the expected plays on the learnt moves.
    learner = PlanLearner(TASK, len(MOVES), PlanConfig(greedy_prior_plays=0), seed=0)
    learner.add_episode(_uniform_plays(TASK))
    move, spread, risk, plays = learner.stats.statistics(np.array([[20.0, 25.0]]))
    np.testing.assert_allclose(move[0, :4], MOVES[:4], atol=0.1)
    np.testing.assert_allclose(move[0, 4:], 0.0, atol=0.1)
    # The spread (the toy's noise is 0.05 mm per axis) is small beside the moves; no play lost a particle.
    assert np.all((spread >= 0) & (spread < 0.15)) and np.all(risk == 0) and np.all(plays > 5)
    # From (10, 25) the target (30, 25) is 20 mm away, 1.5 mm tolerance, 0.5 mm per play: about 37 plays.
    values = learner.lattice.interpolate(learner.values_greedy[0], np.array([[10.0, 25.0], [30.0, 20.0]]))
    assert 35 <= values[0] <= 40 and 6 <= values[1] <= 9
    assert learner.act(np.array([[10.0, 25.0]]), explore=False) == 0             # right
    assert learner.act(np.array([[30.0, 20.0]]), explore=False) == 2             # down (y grows downwards)
    q = learner.q_values(np.array([[[10.0, 25.0]]]))
    assert q.shape == (1, len(MOVES)) and q[0].argmax() == 0 and q[0, 0] == pytest.approx(-values[0], abs=1.5)
    # The greedy policy's pessimism (the default) counts seldom-seen moves shorter: more plays to go, same way.
    cautious = PlanLearner(TASK, len(MOVES), PlanConfig(), seed=0)
    cautious.add_episode(_uniform_plays(TASK))
    more = cautious.lattice.interpolate(cautious.values_greedy[0], np.array([10.0, 25.0]))
    assert values[0] < more and cautious.act(np.array([[10.0, 25.0]]), explore=False) == 0


def test_the_box_is_a_soft_wall_that_steers_back_in():
    learner = PlanLearner(TASK, len(MOVES), PlanConfig(), seed=0)
    learner.add_episode(_uniform_plays(TASK))
    lo = learner.lattice.lo
    # At the top edge of the box (y at its minimum) "up" leaves it: never the choice, even towards a target above.
    edge = np.array([[20.0, lo[1] + 0.1]])
    assert learner.act(edge, explore=False) != 3
    cost = -learner.q_values(edge[None])[0]
    assert cost[3] > cost[0] + learner.config.wall_plays_per_mm * 0.2          # 0.4 mm beyond the box
    # A particle beyond the box (pushed out by noise) is brought back in first.
    assert learner.act(np.array([[20.0, lo[1] - 2.0]]), explore=False) == 2


def test_optimism_explores_untried_notes_before_any_random_note():
    config = PlanConfig(**FAST)
    assert config.epsilon_from_episode >= 4      # no random notes in the episodes below: the optimism explores
    learner = PlanLearner(TASK, len(MOVES), config, seed=0)
    env = DriftPlate([(10.0, 25.0)], [(30.0, 25.0)], box=False)
    counts = []
    for episode in range(4):
        batch, success = learning.run_episode(env, lambda xy: learner.act(xy, explore=True), TASK, 60, seed=episode)
        learner.add_episode(batch)
        counts.append((np.bincount(batch.action, minlength=len(MOVES)), success, len(batch)))
    # Nothing is known in the first episode: every note is tried (ties broken at random), none of them often.
    assert np.all(counts[0][0] >= 3) and not counts[0][1]
    # Then the optimism is spent: the plays settle on the note that moves right, in the optimal 37 plays or so.
    for played, success, plays in counts[2:]:
        assert success and plays <= 40 and played[0] == plays
    # Optimism is spent where data are: after many plays near the start every note's optimism is gone there.
    learner.add_episode(_uniform_plays(TASK))
    _, _, _, plays = learner.stats.statistics(np.array([[10.0, 25.0]]))
    shift = learner._optimistic_shift(np.array([[10.0, 25.0]]), None, TASK.target_mm[0], plays, 0.3)
    assert np.all(np.linalg.norm(shift, axis=-1) < 0.3 * config.prior_plays / (config.prior_plays + 5))


def test_random_notes_begin_after_epsilon_from_episode_and_leave_the_stream_alone_before():
    xy = np.array([[15.0, 25.0]])
    config = PlanConfig(**FAST, epsilon=1.0, epsilon_from_episode=2, start_fraction=0.0)
    learner = PlanLearner(TASK, len(MOVES), config, seed=0)
    without = PlanLearner(TASK, len(MOVES), PlanConfig(**FAST, epsilon=0.0, start_fraction=0.0), seed=0)
    for episode in range(2):
        assert learner.exploration() == 0.0
        # Before the gate the plays, and the generator's draws, are those of a learner without random notes.
        assert [learner.act(xy, explore=True) for _ in range(5)] == [without.act(xy, explore=True) for _ in range(5)]
        assert learner.rng.bit_generator.state == without.rng.bit_generator.state
        batch = _uniform_plays(TASK, n=40, seed=episode)
        learner.add_episode(batch)
        without.add_episode(batch)
    assert learner.exploration() == 1.0
    reference = np.random.default_rng(0)
    reference.bit_generator.state = learner.rng.bit_generator.state
    drawn = []
    for _ in range(6):
        reference.random()
        drawn.append(int(reference.integers(len(MOVES))))
    assert [learner.act(xy, explore=True) for _ in range(6)] == drawn       # every play a uniformly random note
    greedy = learner.act(xy, explore=False)
    assert greedy == without.act(xy, explore=False)                         # the evaluated policy plays none


def test_the_plan_learner_moves_two_particles_on_the_toy_plate():
    start, target = [(10.0, 15.0), (10.0, 35.0)], [(25.0, 15.0), (25.0, 35.0)]
    task = Task(np.array(target), 1.5, (50.0, 50.0), np.array(start))
    result = learning.train(DriftPlate(start, target), task, PlanConfig(**FAST), 6, seed=0, max_plays=80)
    ev = evaluate(DriftPlate(start, target, box=False), lambda xy: result.learner.act(xy, explore=False),
                           task, 5, 80, seed=3)
    assert ev.success.all() and np.median(ev.plays) < 40                     # 27 plays at 0.5 mm per play


def _train(episodes, extra=None, **kw):
    env = DriftPlate([(10.0, 25.0)], [(30.0, 25.0)])
    eval_env = DriftPlate([(10.0, 25.0)], [(30.0, 25.0)], box=False)
    # Random notes from the third episode on: a resumed run continues them as the uninterrupted one does.
    return learning.train(env, TASK, PlanConfig(**FAST, plan_dense_episodes=2, plan_every=2, epsilon=0.3,
                                                epsilon_from_episode=2, **(extra or {})), episodes, seed=7,
                          max_plays=40, eval_env=eval_env, eval_every=2, eval_rollouts=2, eval_max_plays=40,
                          snapshot_episodes=(1, 3), **kw)


def _through_a_file(state):
    buffer = io.BytesIO()
    torch.save(state.to_dict(), buffer)
    buffer.seek(0)
    return learning.TrainingState.from_dict(torch.load(buffer, weights_only=True))


@pytest.mark.parametrize("extra", [{}, {"start_fraction": 1.0, "greedy_fraction": 0.5, "greedy_from_episode": 1}],
                         ids=["defaults", "returns-and-greedy-episodes"])
def test_a_resumed_plan_run_gives_exactly_the_numbers_of_an_uninterrupted_one(extra):
    # The episode's way back to the start and its greedy draw are restored with the plans they follow.
    full = _train(5, extra)
    # A run of 5 episodes checkpointed after 3 of them (its environment continues from the saved generator).
    cut = []
    _train(5, extra, checkpoint_every=3, on_checkpoint=cut.append)
    resumed = _train(5, extra, resume=_through_a_file(cut[0]))
    assert cut[0].episode == 3 and resumed.log == full.log
    for key, value in full.learner.training_state().items():
        other = resumed.learner.training_state()[key]
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, other), key
    for key in ("rbf_weights", "values_greedy"):
        assert torch.equal(resumed.learner.state_dict()[key], full.learner.state_dict()[key])
    assert {k: v.as_dict() for k, v in resumed.checkpoints.items()}.keys() == full.checkpoints.keys()


def test_the_greedy_policy_is_restored_from_its_state_dict():
    result = _train(3)
    learner = PlanLearner(TASK, len(MOVES), PlanConfig(**FAST, plan_dense_episodes=2, plan_every=2), seed=0)
    learner.load_state_dict(result.learner.state_dict())
    probe = np.random.default_rng(0).uniform(5, 40, (6, 1, 2))
    np.testing.assert_array_equal(learner.q_values(probe), result.learner.q_values(probe))


def test_plan_configuration_validates_its_combination_rule():
    with pytest.raises(ValueError, match="combine"):
        PlanLearner(TASK, 4, PlanConfig(combine="max"), seed=0)
    assert learning.config_from_dict("plan", {"optimism_mm": 0.2}).optimism_mm == 0.2
    with pytest.raises(ValueError, match="unknown plan setting"):
        learning.config_from_dict("plan", {"gamma": 0.9})


def test_chladni_train_offers_the_plan_algorithm(tmp_path, reference0, capsys):
    from chladni_models.runs.folder import load_policy
    from pipelines.cli import main

    plate = tmp_path / "ref.parquet"
    reference0.write(plate)
    out = tmp_path / "run"
    code = main(["train", "--model", str(plate), "--start", "10,10", "--target", "16,10", "--episodes", "2",
                 "--algo", "plan", "--set", "lattice_mm=1.0", "--max-plays", "20", "--eval-every", "0",
                 "--seed", "0", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    learner, doc = load_policy(out)
    assert doc["algo"] == "plan" and isinstance(learner, PlanLearner) and doc["config"]["lattice_mm"] == 1.0


def test_the_fast_lookahead_gives_the_numbers_of_the_plain_one():
    # The play's lookahead interpolates from cell tables, coordinate first; the plan's matrices and the tests
    # above use weights/interpolate/outside_mm: the same numbers, bit for bit.
    from chladni_models.learning.lattice import sigma_coordinates, sigma_points
    from chladni_models.learning.nfq import RBFNetwork

    lat = Lattice(np.array([2.0, 4.0]), np.array([10.0, 8.5]), 0.75)
    rng = np.random.default_rng(3)
    value = rng.uniform(0, 50, lat.size)
    mean, spread = rng.uniform(0, 12, (5, 7, 2)), rng.uniform(0, 0.5, (5, 7, 2))   # partly beyond the box
    points = sigma_points(mean, spread)                                             # (5, 7, 4, 2)
    coordinate_first = sigma_coordinates(mean, spread)                              # (2, 4, 5, 7)
    np.testing.assert_array_equal(coordinate_first, points.transpose(3, 2, 0, 1))
    plain = lat.interpolate(value, points) + 50.0 * lat.outside_mm(points)
    assert np.any(lat.outside_mm(points) > 0) and np.any(lat.outside_mm(points) == 0)
    np.testing.assert_array_equal(lat.walled_values(lat.corners(value), coordinate_first, 50.0),
                                  plain.transpose(2, 0, 1))
    learner = PlanLearner(TASK, len(MOVES), PlanConfig(**FAST), seed=0)
    xy = rng.uniform(0, 50, (9, 2))
    np.testing.assert_array_equal(learner.stats.features(xy), RBFNetwork.features(learner.stats, xy))


def test_the_greedy_policy_stops_counting_on_a_move_its_episode_saw_fail():
    config = PlanConfig(**FAST, memory_radius_mm=1.0, memory_prior_plays=0.2)
    learner = PlanLearner(TASK, len(MOVES), config, seed=0)
    learner.add_episode(_uniform_plays(TASK))
    plain = PlanLearner(TASK, len(MOVES), PlanConfig(**FAST), seed=0)
    plain.add_episode(_uniform_plays(TASK))
    xy = np.array([[15.0, 25.0]])
    assert learner.act(xy, explore=False) == 0 == plain.act(xy, explore=False)          # right, to the target
    # Note 0 took the particle left instead (a spot where the learnt move is wrong): the policy that remembers
    # its episode no longer counts on it there; the memoryless one (a function of the position) plays it again.
    back = xy - [[0.4, 0.0]]
    assert learner.act(back, explore=False) != 0 and plain.act(back, explore=False) == 0
    # The training episodes keep a memory of their own (the greedy rollouts must not change the training).
    assert len(learner._memory[False]) == 1 and not len(learner._memory[True])
    # A position that no play can have led to starts a new episode (a reset): the memory is forgotten.
    far = np.array([[30.0, 10.0]])
    assert learner.act(far, explore=False) == plain.act(far, explore=False) and not len(learner._memory[False])
    assert learner.act(back, explore=False) == 0
    # So does the end of a training episode.
    learner.act(far, explore=False)
    learner.add_episode(_uniform_plays(TASK, n=50, seed=1))
    assert not len(learner._memory[False]) and learner._memory[False]._last is None


def test_greedy_training_episodes_play_the_evaluated_policy():
    config = PlanConfig(**FAST, greedy_fraction=1.0, greedy_from_episode=0, start_fraction=0.0)
    learner = PlanLearner(TASK, len(MOVES), config, seed=0)
    learner.add_episode(_uniform_plays(TASK))
    xy = np.random.default_rng(5).uniform(8, 32, (20, 1, 2))
    assert [learner.act(p, explore=True) for p in xy] == [learner.act(p, explore=False) for p in xy]
    optimistic = PlanLearner(TASK, len(MOVES), PlanConfig(**FAST, start_fraction=0.0), seed=0)
    optimistic.add_episode(_uniform_plays(TASK))
    assert [optimistic.act(p, explore=True) for p in xy] != [optimistic.act(p, explore=False) for p in xy]


def test_a_greedy_rollout_starts_without_the_memory_of_the_one_before():
    config = PlanConfig(**FAST, memory_radius_mm=1.0, memory_prior_plays=0.2)
    learner = PlanLearner(TASK, len(MOVES), config, seed=0)
    learner.add_episode(_uniform_plays(TASK))
    xy = np.array([[15.0, 25.0]])
    learner.act(xy, explore=False)
    learner.act(xy - [[0.4, 0.0]], explore=False)  # note 0 went the wrong way: remembered, within the reset rule
    assert len(learner._memory[False]) == 1
    learner.begin_rollout()
    assert not len(learner._memory[False]) and learner._memory[False]._last is None
    assert learner.act(xy - [[0.4, 0.0]], explore=False) == 0  # the next rollout counts on the learnt move again
    # The evaluations call it after each reset: rollouts of one evaluation are those of separate evaluations.
    calls = []
    env = DriftPlate([(10.0, 25.0)], [(30.0, 25.0)], box=False)
    together = evaluate(env, lambda p: learner.act(p, explore=False), TASK, 3, 40, seed=5,
                                 on_reset=lambda: (calls.append(1), learner.begin_rollout()))
    apart = [evaluate(env, lambda p: learner.act(p, explore=False), TASK, 1, 40, seed=5 + i,
                               on_reset=learner.begin_rollout) for i in range(3)]
    assert len(calls) == 3
    assert together.plays.tolist() == [int(a.plays[0]) for a in apart]
