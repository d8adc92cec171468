"""The Gymnasium environment chladni/PlateManipulation-v0: API checks, seeding, rewards, episode ends."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from chladni_models import PlateModel
from chladni_models.core.task import START_MODES, TRAIN_MAX_PLAYS
from chladni_models.simulation.env import ENV_ID, PlateEnv, Rig, SimulatedRig
from chladni_models.simulation.simulator import Simulator


def drift_model(dx: float, dy: float = 0.0, std: float = 1e-4) -> PlateModel:
    xs = np.linspace(0.0, 50.0, 11)
    shape = (3, 11, 11)
    sign = np.array([1.0, -1.0, 0.0])[:, None, None]
    return PlateModel(xs, xs, np.full(shape, dx) * sign, np.full(shape, dy) * sign, np.full(shape, std),
                      np.full(shape, std))


@pytest.fixture(scope="module")
def plate_path(tmp_path_factory, reference0):
    path = tmp_path_factory.mktemp("env") / "plate.parquet"
    reference0.write(path)
    return path


def test_registered_and_made_from_a_path(plate_path):
    assert ENV_ID in gymnasium.registry
    env = gymnasium.make(ENV_ID, model=plate_path, start=[(10, 10)], target=[(40, 10)], tolerance_mm=1.5,
                         start_mode="fixed")
    obs, info = env.reset(seed=0)
    assert env.action_space == gymnasium.spaces.Discrete(52)
    assert obs.dtype == np.float32 and obs.shape == (1, 2)
    np.testing.assert_allclose(obs, [[10, 10]])
    assert env.observation_space.contains(obs)
    assert not info["success"] and not info["failure"]


@pytest.mark.parametrize("mode", ["fixed", "box", "uniform"])
def test_check_env_passes(reference0, mode):
    env = PlateEnv(model=reference0, start=[(10, 10), (30, 35)], target=[(40, 10), (20, 20)], start_mode=mode)
    check_env(env, skip_render_check=True)


def rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    rewards = []
    for a in actions:
        obs, r, term, trunc, _ = env.step(int(a))
        trace.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(trace), np.array(rewards)


@pytest.mark.parametrize("mode", ["fixed", "box"])
def test_same_seed_same_rollout_other_seed_another(reference0, mode):
    actions = np.random.default_rng(0).integers(0, 52, 40)
    env = PlateEnv(model=reference0, start=[(10, 12)], target=[(40, 30)], start_mode=mode)
    a_obs, a_rew = rollout(env, 5, actions)
    other = PlateEnv(model=reference0, start=[(10, 12)], target=[(40, 30)], start_mode=mode)
    b_obs, b_rew = rollout(other, 5, actions)
    np.testing.assert_array_equal(a_obs, b_obs)
    np.testing.assert_array_equal(a_rew, b_rew)
    c_obs, _ = rollout(env, 6, actions)
    n = min(len(a_obs), len(c_obs))
    assert np.abs(a_obs[1:n] - c_obs[1:n]).max() > 1e-3
    # Re-seeding the same instance reproduces the first rollout.
    d_obs, _ = rollout(env, 5, actions)
    np.testing.assert_array_equal(a_obs, d_obs)


def test_start_modes_draw_where_they_should(reference0):
    env = PlateEnv(model=reference0, start=[(10, 30)], target=[(40, 10)], start_mode="box")
    starts = np.array([env.reset(seed=s)[0][0] for s in range(200)])
    assert np.all((starts >= [10, 10]) & (starts <= [40, 30]))
    assert starts[:, 0].std() > 5 and starts[:, 1].std() > 3
    env = PlateEnv(model=reference0, target=[(40, 10)], start_mode="uniform")
    starts = np.array([env.reset(seed=s)[0][0] for s in range(200)])
    assert np.all((starts >= 0) & (starts <= 50)) and starts.std(0).min() > 10
    obs, _ = env.reset(seed=1, options={"start": [(3.0, 4.0)]})
    np.testing.assert_allclose(obs, [[3, 4]])


def test_reward_is_the_summed_projection_towards_the_targets(reference0):
    env = PlateEnv(model=reference0, start=[(10, 10), (30, 30)], target=[(40, 10), (30, 5)])
    _, info = env.reset(seed=2)
    before = info["positions_mm"]
    _, reward, _, _, info = env.step(17)
    after = info["positions_mm"]
    target = np.array([(40, 10), (30, 5)], float)
    unit = (target - before) / np.linalg.norm(target - before, axis=1, keepdims=True)
    assert reward == pytest.approx(float(((after - before) * unit).sum()))


def test_success_terminates():
    env = PlateEnv(model=drift_model(1.0), start=[(10, 25)], target=[(15, 25)], tolerance_mm=0.6)
    env.reset(seed=0)
    for _ in range(9):
        _, reward, term, trunc, info = env.step(0)
        assert reward == pytest.approx(1.0, abs=1e-3)
        if term:
            break
    assert info["plays"] == 5 and info["success"] and not info["failure"] and not trunc


def test_leaving_the_plate_terminates_as_failure():
    env = PlateEnv(model=drift_model(1.0), start=[(47.5, 25), (20, 20)], target=[(10, 25), (20, 25)])
    obs, _ = env.reset(seed=0)
    for _ in range(9):
        obs, _, term, trunc, info = env.step(0)
        if term:
            break
    assert info["plays"] == 3 and info["failure"] and not info["success"] and not trunc
    np.testing.assert_array_equal(info["off_plate"], [True, False])
    assert info["positions_mm"][0, 0] > 50 and env.observation_space.contains(obs)


def test_a_cell_without_data_loses_the_particle_with_a_finite_observation_and_reward():
    model = drift_model(1.0)
    model.fields["dx_mm"][:, 5, 7] = np.nan                       # node (35, 25) mm unsupported
    env = PlateEnv(model=model, start=[(25.5, 25)], target=[(45, 25)])
    obs, _ = env.reset(seed=0)
    rewards = []
    for _ in range(9):
        obs, reward, term, _, info = env.step(0)
        rewards.append(reward)
        if term:
            break
    assert info["failure"] and not info["success"]
    assert np.all(np.isfinite(rewards)) and env.observation_space.contains(obs)
    assert rewards[-1] == 0.0 and obs[0, 0] < 35               # last known position, no progress counted


def test_the_play_limit_belongs_to_the_registration(tmp_path):
    plate = tmp_path / "drift.parquet"
    drift_model(1.0).write(plate)
    env = gymnasium.make(ENV_ID, model=plate, start=[(10, 25)], target=[(40, 25)], max_episode_steps=7)
    env.reset(seed=0)
    for _ in range(19):
        _, _, term, trunc, info = env.step(2)  # note 2 does not move anything
        if term or trunc:
            break
    assert trunc and not term and info["plays"] == 7
    # The registered default is the paper's 110 plays; a PlateEnv built directly has no limit of its own.
    assert gymnasium.spec(ENV_ID).max_episode_steps == TRAIN_MAX_PLAYS == 110
    direct = PlateEnv(model=drift_model(1.0), start=[(10, 25)], target=[(40, 25)])
    direct.reset(seed=0)
    assert not any(direct.step(2)[3] for _ in range(200))


class ScriptedRig:
    """A stand-in for the real rig: moves the particle 1 mm right per note index, records what it was told."""

    n_notes = 4
    plate_size_mm = (50.0, 50.0)

    def __init__(self):
        self.played = []
        self.xy = None

    def reset(self, xy_mm, rng):
        self.xy = np.array(xy_mm, float) + 0.25  # a real rig cannot place particles exactly
        return self.xy.copy()

    def play(self, note):
        self.played.append(note)
        self.xy = self.xy + np.array([float(note), 0.0])
        return self.xy.copy(), (self.xy < 0).any(1) | (self.xy > 50).any(1)


def test_env_only_needs_the_rig_interface():
    rig = ScriptedRig()
    assert isinstance(rig, Rig)
    assert isinstance(SimulatedRig(Simulator(drift_model(1.0))), Rig)
    env = PlateEnv(rig=rig, start=[(10, 10)], target=[(20, 10)], tolerance_mm=0.5)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs, [[10.25, 10.25]])
    _, reward, term, _, _ = env.step(3)
    assert rig.played[-1] == 3 and reward == pytest.approx(3.0, abs=0.01) and not term
    assert env.action_space.n == 4


def test_bad_arguments_raise(reference0):
    with pytest.raises(ValueError, match="start"):
        PlateEnv(model=reference0, target=[(40, 10)], start_mode="fixed")
    with pytest.raises(ValueError, match="plate"):
        PlateEnv(model=reference0, start=[(10, 10)], target=[(60, 10)])
    with pytest.raises(ValueError, match="targets"):
        PlateEnv(model=reference0, start=[(10, 10), (1, 1)], target=[(40, 10)])
    with pytest.raises(ValueError, match="start_mode"):
        PlateEnv(model=reference0, start=[(10, 10)], target=[(40, 10)], start_mode="grid")
    env = PlateEnv(model=reference0, start=[(10, 10)], target=[(40, 10)])
    with pytest.raises(RuntimeError):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(52)
    assert START_MODES == ("fixed", "box", "uniform")
