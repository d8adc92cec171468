"""Episodes played together: the simulator's per-plate generators and its path for a few particles,
PlateVectorEnv, and the greedy evaluations on it, each against the one-at-a-time numbers they must equal."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import chladni_models.simulation.simulator as simulator_module
from chladni_models import learning
from chladni_models.core import episodes
from chladni_models.core.episodes import evaluate
from chladni_models.core.task import Task
from chladni_models.learning.plan import PlanConfig
from chladni_models.runs.training import simulated_envs
from chladni_models.simulation import env as envs
from chladni_models.simulation.simulator import Simulator

START, TARGET = [(10.0, 12.0)], [(38.0, 14.0)]


def _general_path(monkeypatch):
    monkeypatch.setattr(simulator_module, "_SMALL_PARTICLES", 0)


@pytest.mark.parametrize("noise", ["gaussian", "none"])
def test_the_path_of_a_few_particles_gives_the_numbers_of_the_general_one(reference0, monkeypatch, noise):
    rng = np.random.default_rng(3)
    cases = []
    for _ in range(200):
        plates, particles = rng.integers(1, 4, 2)
        xy = rng.uniform(-2.0, 52.0, (plates, particles, 2))  # some start or end off the plate
        cases.append((xy, rng.integers(0, reference0.n_notes, plates)))
    cases[0][0][0, 0, 0] = np.nan                             # a lost position: off the plate, no hang
    small, general = Simulator(reference0, seed=1, noise=noise), Simulator(reference0, seed=1, noise=noise)
    with np.errstate(invalid="ignore"):        # the lost position's cell index
        fast = [small.step(xy, notes) for xy, notes in cases]
        _general_path(monkeypatch)
        slow = [general.step(xy, notes) for xy, notes in cases]
    for (a, off_a), (b, off_b) in zip(fast, slow, strict=True):
        assert np.array_equal(a, b, equal_nan=True) and np.array_equal(off_a, off_b)
    assert fast[0][1][0, 0]
    assert any(off.any() and not off.all() for _, off in fast)


@pytest.mark.parametrize("particles", [1, 3, 40])       # 40: more than the few of the fast path
def test_plates_with_their_own_generators_step_as_separate_calls(reference0, particles):
    sim = Simulator(reference0, seed=0)
    xy = np.random.default_rng(1).uniform(8.0, 42.0, (5, particles, 2))
    notes = np.array([0, 7, 7, 30, 51])
    together, off = sim.step(xy, notes, rngs=[np.random.default_rng(100 + b) for b in range(5)])
    for b in range(5):
        sim.rng = np.random.default_rng(100 + b)
        alone, off_alone = sim.step(xy[b], int(notes[b]))
        assert np.array_equal(together[b], alone) and np.array_equal(off[b], off_alone)
    with pytest.raises(ValueError, match="3 generators for 5 plates"):
        sim.step(xy, notes, rngs=[np.random.default_rng(0)] * 3)


def _vector(model, n, **kw):
    return gymnasium.make_vec(envs.ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", model=model, **kw)


def test_each_copy_of_the_vector_env_is_the_episode_of_a_single_env_with_its_seed(reference0):
    kw = {"start": [(10, 10), (30, 30)], "target": [(40, 10), (20, 40)], "start_mode": "box",
          "max_episode_steps": 30}
    vec = _vector(reference0, 4, **kw)
    assert isinstance(vec.unwrapped, envs.PlateVectorEnv)
    singles = [gymnasium.make(envs.ENV_ID, model=reference0, **kw) for _ in range(4)]
    obs, _ = vec.reset(seed=11)
    for i, env in enumerate(singles):
        assert np.array_equal(env.reset(seed=11 + i)[0], obs[i])
    rng = np.random.default_rng(0)
    ended = np.zeros(4, bool)
    for _ in range(35):
        notes = rng.integers(0, reference0.n_notes, 4)
        before = obs.copy()
        obs, reward, terminated, truncated, info = vec.step(notes)
        for i, env in enumerate(singles):
            if ended[i]:                        # an ended copy stays as it was until it is reset
                assert np.array_equal(obs[i], before[i]) and reward[i] == 0.0
                assert terminated[i] or truncated[i]
                continue
            o, r, te, tr, inf = env.step(int(notes[i]))
            assert np.array_equal(o, obs[i]) and r == reward[i] and (te, tr) == (terminated[i], truncated[i])
            assert np.array_equal(inf["positions_mm"], info["positions_mm"][i]) and inf["plays"] == info["plays"][i]
            ended[i] = te or tr
    assert ended.all() and truncated.any()      # the play limit is the registration's, as TimeLimit's
    # A partial reset starts the masked copies only, from their own seeds.
    obs, _ = vec.reset(seed=[5, None, None, None], options={"reset_mask": [True, False, False, False]})
    assert np.array_equal(obs[0], singles[0].reset(seed=5)[0])
    assert np.array_equal(vec.step(np.zeros(4, np.int64))[0][0], singles[0].step(0)[0])


def test_the_vector_env_refuses_what_the_single_one_refuses(reference0):
    vec = envs.PlateVectorEnv(2, model=reference0, start=START, target=TARGET)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros(2, np.int64))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="2 note indices"):
        vec.step(np.zeros(3, np.int64))
    with pytest.raises(ValueError, match="note indices 0-51"):
        vec.step(np.array([0, 52]))
    with pytest.raises(ValueError, match="2 seeds"):
        vec.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="num_envs"):
        envs.PlateVectorEnv(0, model=reference0, start=START, target=TARGET)
    with pytest.raises(ValueError, match="start_mode"):
        envs.PlateVectorEnv(2, model=reference0, start=START, target=TARGET, start_mode="anywhere")


def _trained(reference0, algo, episodes=12, **config):
    env = gymnasium.make(envs.ENV_ID, model=reference0, start=START, target=TARGET, start_mode="box")
    task = Task.from_env(env, TARGET, 1.5, start_mm=START)
    cfg = PlanConfig(lattice_mm=1.0, plan_max_updates=50, **config) if algo == "plan" else (
        learning.config_from_dict(algo, config))
    return learning.train(env, task, cfg, episodes, seed=3, eval_env=None).learner, task


@pytest.mark.parametrize("algo, config", [("plan", {}), ("plan", {"memory_radius_mm": 0.0}), ("nfq", {})])
def test_an_evaluation_on_the_vector_env_gives_the_numbers_of_one_rollout_at_a_time(reference0, algo, config):
    learner, task = _trained(reference0, algo, **config)
    single = gymnasium.make(envs.ENV_ID, model=reference0, start=START, target=TARGET, max_episode_steps=60)
    policy = lambda xy: learner.act(xy, explore=False)  # noqa: E731
    on_reset = getattr(learner, "begin_rollout", None)
    one_by_one = evaluate(single, policy, task, 7, 60, seed=21, on_reset=on_reset)
    for copies in (3, 7, 10):                  # fewer copies than rollouts, as many, more
        together = evaluate(_vector(reference0, copies, start=START, target=TARGET, max_episode_steps=60), policy,
                            task, 7, 60, seed=21, on_reset=on_reset,
                            batch_policy=getattr(learner, "act_rollouts", None))
        for a, b in zip(one_by_one, together, strict=True):
            assert np.array_equal(a, b)
    assert len(set(one_by_one.return_60.tolist())) == 7     # the rollouts differ: their seeds are theirs


def test_an_evaluation_on_a_vector_env_needs_what_keeps_rollouts_apart(reference0):
    learner, task = _trained(reference0, "plan", episodes=2)
    vec = _vector(reference0, 2, start=START, target=TARGET)
    with pytest.raises(ValueError, match="batch_policy"):
        evaluate(vec, lambda xy: learner.act(xy, explore=False), task, 2, 20, seed=0, on_reset=learner.begin_rollout)
    auto = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make(envs.ENV_ID, model=reference0, start=START,
                                                                  target=TARGET)] * 2)
    with pytest.raises(ValueError, match="autoreset"):
        evaluate(auto, lambda xy: 0, task, 2, 20, seed=0)


def test_a_run_evaluates_on_a_vector_env_with_the_numbers_of_single_ones(reference0):
    options = {"start": START, "target": TARGET, "tolerance_mm": 1.5}
    make_env = simulated_envs(reference0, options)
    assert isinstance(make_env(start_mode="fixed", max_plays=50, num_envs=4).unwrapped, envs.PlateVectorEnv)
    env = make_env(start_mode="box", max_plays=50)
    task = Task.from_env(env, TARGET, 1.5, start_mm=START)
    runs = [learning.train(make_env(start_mode="box", max_plays=50), task, PlanConfig(lattice_mm=1.0), 6, seed=2,
                           max_plays=50, eval_env=eval_env, eval_every=2, eval_rollouts=4, eval_max_plays=50)
            for eval_env in (make_env(start_mode="fixed", max_plays=50),
                             make_env(start_mode="fixed", max_plays=50, num_envs=4))]
    assert runs[0].checkpoints == runs[1].checkpoints and runs[0].log == runs[1].log


def test_the_learnt_statistics_of_several_rollouts_are_those_of_each_alone(reference0):
    learner, _ = _trained(reference0, "plan", episodes=4)
    xy = np.random.default_rng(4).uniform(8.0, 40.0, (12, 1, 2))
    together = learner.stats.statistics(xy, groups=12)
    alone = [learner.stats.statistics(xy[i]) for i in range(12)]
    for k in range(4):
        assert np.array_equal(together[k], np.concatenate([a[k] for a in alone]))


def _corrected_alone(memory, xy_mm, move, radius_mm, prior_plays):
    """The correction of one rollout written out plainly: per position, each note's kernel-weighted sums over
    the memory's plays in their order (one bincount per sum), then the prior-weighted mean with the learnt move."""
    n = len(memory)
    if not n:
        return move
    xy, note, seen = memory._xy[:n], memory._note[:n], memory._move[:n]
    k = np.exp(-0.5 * ((xy_mm[:, None, :] - xy[None]) ** 2).sum(-1) / radius_mm ** 2)
    out = np.empty_like(move)
    for i in range(len(xy_mm)):
        weight = np.bincount(note, k[i], move.shape[1])
        total = np.stack([np.bincount(note, k[i] * seen[:, 0], move.shape[1]),
                          np.bincount(note, k[i] * seen[:, 1], move.shape[1])], axis=-1)
        out[i] = (prior_plays * move[i] + total) / (prior_plays + weight)[:, None]
    return out


@pytest.mark.parametrize("particles", [1, 2])
def test_the_memories_of_several_rollouts_correct_as_each_alone(particles):
    from chladni_models.learning.plan_memory import EpisodeMemory, correct_rollouts

    rng = np.random.default_rng(6)
    memories = []
    for size in (0, 5, 40, 1, 17):              # an empty memory keeps the learnt moves as they are
        memory = EpisodeMemory()
        for _ in range(size):
            memory._append(rng.uniform(0, 50, 2), int(rng.integers(0, 52)), rng.normal(0, 0.5, 2))
        memories.append(memory)
    xy = rng.uniform(0, 50, (5, particles, 2))
    move = rng.normal(0, 0.5, (5 * particles, 52, 2))
    together = correct_rollouts(memories, xy, move, 3.0, 1.0)
    for i, memory in enumerate(memories):
        rows = slice(i * particles, (i + 1) * particles)
        assert np.array_equal(together[rows], _corrected_alone(memory, xy[i], move[rows], 3.0, 1.0))
    assert np.array_equal(together[:particles], move[:particles])
    assert not np.array_equal(together[particles:], move[particles:])


@pytest.mark.parametrize("algo, settings", [("plan", {"lattice_mm": 1.0, "plan_max_updates": 50}), ("nfq", {})])
def test_chladni_evaluate_plays_the_rollouts_of_one_at_a_time(tmp_path, reference0, algo, settings):
    from chladni_models.runs.evaluation import EVAL_COPIES, evaluate_run
    from chladni_models.runs.folder import load_policy
    from chladni_models.runs.training import new_run, train_run

    plate = tmp_path / "ref0.parquet"
    reference0.write(plate)
    run = new_run(tmp_path / "run", plate, START, TARGET, algo=algo, settings=settings, episodes=3, seed=1,
                  eval_every=0)
    train_run(run)
    rollouts = EVAL_COPIES + 3                  # a full batch and a part of one
    result = evaluate_run(tmp_path / "run", plate, rollouts=rollouts, max_plays=60, seed=5, baselines=())
    learner, _ = load_policy(tmp_path / "run")
    single = gymnasium.make(envs.ENV_ID, model=reference0, start=START, target=TARGET, max_episode_steps=60)
    alone = [evaluate(single, lambda xy: learner.act(xy, explore=False), learner.task, 1, 60, seed=5 + i,
                      on_reset=getattr(learner, "begin_rollout", None)) for i in range(rollouts)]
    expected = episodes.EvaluationResult(*(np.concatenate([getattr(p, f) for p in alone])
                                           for f in ("success", "plays", "return_60", "off_plate")), 60)
    assert result.policy == expected.summary()
    assert len(set(np.concatenate([p.return_60 for p in alone]).tolist())) == rollouts
