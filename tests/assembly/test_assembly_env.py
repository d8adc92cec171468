"""The Gymnasium environment of assembly, chladni/ShapeAssembly-v0: Gymnasium's checker, the reward as the
decrease of the aligned cost, reset(seed=) as the only randomness, and a short Stable-Baselines3 run."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import chladni_models  # noqa: F401  (registers the ids)
from chladni_models.assembly import ASSEMBLY_MAX_PLAYS, ShapeAssemblyEnv, best_placement, target_points
from chladni_models.plates.reference import reference_plate


@pytest.fixture(scope="module")
def plate():
    return reference_plate(0, grid=21, n_notes=8)


def test_the_environment_passes_gymnasiums_checker(plate):
    env = ShapeAssemblyEnv(plate, shape="ring", n_particles=8)
    check_env(env, skip_render_check=True)


def test_it_is_registered_with_the_play_limit_of_the_issue(plate):
    env = gymnasium.make("chladni/ShapeAssembly-v0", model=plate, shape="letter_z", n_particles=6)
    assert env.spec.max_episode_steps == ASSEMBLY_MAX_PLAYS
    assert env.observation_space.shape == (6, 2) and env.action_space.n == 8
    short = gymnasium.make("chladni/ShapeAssembly-v0", model=plate, n_particles=6, max_episode_steps=3)
    short.reset(seed=0)
    ends = [short.step(0)[3] for _ in range(3)]
    assert ends == [False, False, True]


def test_the_reward_is_the_decrease_of_the_aligned_cost(plate):
    env = ShapeAssemblyEnv(plate, shape="letter_l", n_particles=10)
    obs, info = env.reset(seed=1)
    targets = target_points("letter_l", 10, 20.0, 0)
    assert info["cost_mm2"] == pytest.approx(best_placement(info["positions_mm"], targets).cost_mm2, rel=1e-12)

    for note in [0, 3, 5, 7, 1]:
        before = info["cost_mm2"]
        obs, reward, terminated, _truncated, info = env.step(note)
        assert reward == pytest.approx(before - info["cost_mm2"])
        assert info["rms_mm"] == pytest.approx(np.sqrt(info["cost_mm2"] / 10))
        assert obs.dtype == np.float32 and env.observation_space.contains(obs)

        if terminated:
            break
    assert info["cost_mm2"] <= best_placement(info["positions_mm"], targets).cost_mm2 + 1e-9


def test_reset_seed_is_the_only_randomness(plate):
    def episode(seed):
        env = ShapeAssemblyEnv(plate, n_particles=7)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for note in range(6):
            out.append(env.step(note % 8)[0])
        return np.stack(out)

    assert np.array_equal(episode(4), episode(4))
    assert not np.array_equal(episode(4), episode(5))


def test_a_particle_over_the_edge_ends_the_episode_and_keeps_its_last_position():
    from chladni_models.plates.model import PlateModel

    xs = np.linspace(0.0, 50.0, 11)
    dx = np.stack([np.full((11, 11), -1.0), np.zeros((11, 11))])  # note 0: 1 mm to the left everywhere
    zero = np.zeros((2, 11, 11))
    env = ShapeAssemblyEnv(PlateModel(xs, xs, dx, zero, zero, zero), n_particles=4, noise="none")
    env.reset(seed=0)
    env._xy[0] = [0.5, 25.0]
    before = env._xy.copy()
    _, reward, terminated, _, info = env.step(0)
    assert terminated and info["failure"] and info["off_plate"].tolist() == [True, False, False, False]
    assert np.array_equal(info["positions_mm"][0], before[0]) and np.isfinite(reward)
    assert np.allclose(info["positions_mm"][1:], before[1:] - [1.0, 0.0])


def test_bad_arguments_are_refused(plate):
    with pytest.raises(ValueError, match="n_particles"):
        ShapeAssemblyEnv(plate, n_particles=1)
    with pytest.raises(ValueError, match="render"):
        ShapeAssemblyEnv(plate, render_mode="human")
    env = ShapeAssemblyEnv(plate, n_particles=3)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="note index"):
        env.step(8)


@pytest.mark.slow
def test_a_stable_baselines3_agent_trains_and_acts_on_it(plate):
    from stable_baselines3 import PPO

    env = gymnasium.make("chladni/ShapeAssembly-v0", model=plate, shape="ring", n_particles=6, max_episode_steps=32)
    agent = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu", verbose=0)
    agent.learn(128)
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
    assert np.isfinite(env.step(int(action))[1])
