"""The learners (chladni_models.learning): the registry, paper-mode networks, targets and LM, the RBF and MLP
learners, env-only access, the interaction loop, learning, seeds."""

from __future__ import annotations

import ast
import dataclasses
import io
import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from chladni_models import learning
from chladni_models.core.episodes import evaluate
from chladni_models.core.task import EpisodeSummary, Task, progress_reward, reached
from chladni_models.learning import MLPConfig, MLPLearner, RBFConfig, RBFLearner, RBFNetwork

torch.set_num_threads(1)  # tiny networks: threads only add overhead on the shared 2-core machine
REPO = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------- a plate-free toy task and an access guard
class DriftEnv(gymnasium.Env):
    """Toy task without any plate model: note 0 moves right, 1 left, 2 down, 3 up (1 mm +- 0.1), notes 4-7 jitter.

    Rewards, ends and spaces follow chladni/PlateManipulation-v0 (progress reward, success / off-plate ends).
    """

    MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [0, 0], [0, 0], [0, 0], [0, 0]], float)

    def __init__(self, start=(10.0, 25.0), target=(30.0, 25.0), tolerance_mm=1.5, max_plays=60, box=True):
        self.start, self.target = np.array([start], float), np.array([target], float)
        self.tolerance_mm, self.max_plays, self.box = tolerance_mm, max_plays, box
        self.observation_space = gymnasium.spaces.Box(0.0, 50.0, shape=(1, 2), dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(len(self.MOVES))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        lo, hi = np.minimum(self.start, self.target), np.maximum(self.start, self.target)
        self.xy = self.np_random.uniform(lo, hi) if self.box else self.start.copy()
        self.t = 0
        return self.xy.astype(np.float32), {}

    def step(self, action):
        new = self.xy + self.MOVES[int(action)] + 0.1 * self.np_random.standard_normal((1, 2))
        u = (self.target - self.xy) / np.linalg.norm(self.target - self.xy)
        reward = float(((new - self.xy) * u).sum())
        self.xy, self.t = new, self.t + 1
        off = bool(np.any((new < 0) | (new > 50)))
        success = bool(np.linalg.norm(new - self.target) <= self.tolerance_mm) and not off
        terminated = success or off
        return (np.clip(new, 0, 50).astype(np.float32), reward, terminated,
                not terminated and self.t >= self.max_plays, {"success": success, "failure": off})


class OnlyGymAPI:
    """Exposes reset, step and the two spaces of an environment and nothing else (any other attribute raises)."""

    def __init__(self, env):
        object.__setattr__(self, "_env", env)
        object.__setattr__(self, "accessed", [])

    def __getattribute__(self, name):
        if name in ("reset", "step", "observation_space", "action_space"):
            object.__getattribute__(self, "accessed").append(name)
            return getattr(object.__getattribute__(self, "_env"), name)
        if name in ("accessed", "__class__"):
            return object.__getattribute__(self, name)
        raise AssertionError(f"the learner reached past the environment API: .{name}")


#: Fast settings of each algorithm for the toy task and the env-only checks.
FAST = {"nfq": {"epsilon_decay_episodes": 3},
        "nfq-mlp": {"iterations": 3, "steps_per_iteration": 40, "batch_size": 256, "hidden": [32, 32],
                    "epsilon_decay_episodes": 3},
        "nfq-paper": {"lm_iterations": 5},
        "plan": {"lattice_mm": 1.0, "plan_max_updates": 50}}


def _train_toy(config, episodes=6, seed=0, env=None):
    env = env if env is not None else DriftEnv()
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    return learning.train(env, task, config, episodes, seed, max_plays=60), task


def _random_return_60(env, task, rollouts, seed):
    rng = np.random.default_rng(seed)
    return evaluate(env, lambda xy: int(rng.integers(env.action_space.n)), task, rollouts, 60, seed)


# ---------------------------------------------------------------- paper mode
def test_paper_networks_are_2_7_1_per_note_and_jacobian_is_exact():
    gen = torch.Generator().manual_seed(0)
    nets = learning.PaperNetworks(52, 2, 7, gen)
    assert nets.params.shape == (52, 7 * 2 + 7 + 7 + 1)
    x = torch.rand((5, 2), dtype=torch.float64, generator=gen) * 2 - 1
    q = nets.q_all(x)
    assert q.shape == (5, 52)
    # One network per note: changing note 3's weights changes only column 3.
    params = nets.params.clone()
    params[3] += 0.5
    changed = (nets.q_all(x, params) - q).abs().amax(0) > 0
    assert changed.tolist() == [i == 3 for i in range(52)]
    # Sigmoid hidden layer, linear output: Q is affine in the output weights.
    w1, b1, w2, b2 = nets._unpack(nets.params)
    hidden = torch.sigmoid(x @ w1[0].T + b1[0])
    assert torch.allclose(q[:, 0], hidden @ w2[0] + b2[0])
    # Row i through its own note's network, and the analytic Jacobian that LM uses equals autograd's.
    note = torch.tensor([7, 7, 0, 51, 7])
    out, jac = nets.forward_rows(x, note, nets.params)
    assert torch.allclose(out, q[torch.arange(5), note])
    auto = torch.autograd.functional.jacobian(lambda par: nets.forward_rows(x, note, par)[0], nets.params.clone())
    assert torch.allclose(jac, auto[torch.arange(5), note], atol=1e-12)


def test_paper_targets_formula():
    reward = np.array([0.5, -0.2, 1.0])
    next_q = np.array([[1.0, 3.0, 2.0], [-1.0, -2.0, -0.5], [7.0, 8.0, 9.0]])
    terminal = np.array([False, False, True])
    got = learning.q_targets_paper(reward, next_q, terminal, 0.9)
    assert np.allclose(got, [0.5 + 0.9 * 3.0, -0.2 + 0.9 * -0.5, 1.0])


def test_paper_refit_uses_previous_networks_for_targets():
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0))
    learner = learning.PaperLearner(task, 4, learning.PaperConfig(validation_fraction=0.0, lm_iterations=100), seed=1)
    rng = np.random.default_rng(0)
    n = 200
    s = rng.uniform(5, 45, (n, 1, 2))
    s2 = s + rng.normal(0, 0.5, (n, 1, 2))
    batch = learning.Transitions(s, rng.integers(0, 4, n), rng.normal(0, 1, n), s2, np.zeros(n, bool),
                            np.zeros(n, bool), np.broadcast_to(task.target_mm, (n, 1, 2)).copy())
    learner.data = batch
    expected = learning.q_targets_paper(batch.reward, learner.q_values(s2), batch.terminal, 0.9)
    learner.fit()
    fitted = learner.q_values(s)[np.arange(n), batch.action]
    # The nets regress on the targets from the previous networks: the fit explains most of their variance.
    resid = expected - fitted
    assert resid.var() < 0.5 * expected.var()


def test_levenberg_marquardt_fits_a_smooth_function_per_note():
    gen = torch.Generator().manual_seed(3)
    nets = learning.PaperNetworks(3, 2, 7, gen)
    x = torch.rand((450, 2), dtype=torch.float64, generator=gen) * 2 - 1
    note = torch.arange(450) % 3
    y = torch.stack([torch.sin(2 * x[:, 0]), x[:, 0] * x[:, 1], torch.tanh(3 * x[:, 1])])[note, torch.arange(450)]
    cfg = learning.PaperConfig(lm_iterations=200)
    params, its = learning.levenberg_marquardt(nets, x, note, y, torch.ones(450, dtype=torch.bool), cfg)
    out, _ = nets.forward_rows(x, note, params)
    rmse = torch.stack([((out - y)[note == a] ** 2).mean().sqrt() for a in range(3)])
    assert torch.all(rmse < 0.02), rmse
    assert np.all(its > 0)


# ---------------------------------------------------------------- the registry and the configurations
def test_registry_names_the_four_algorithms_in_order_with_their_classes_and_defaults():
    assert list(learning.ALGORITHMS) == ["nfq", "nfq-mlp", "nfq-paper", "plan"] and learning.DEFAULT_ALGORITHM == "nfq"
    expected = {"nfq": (RBFConfig, RBFLearner, 20), "nfq-mlp": (MLPConfig, MLPLearner, 20),
                "nfq-paper": (learning.PaperConfig, learning.PaperLearner, 200),
                "plan": (learning.PlanConfig, learning.PlanLearner, 100)}
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    for name, algorithm in learning.ALGORITHMS.items():
        assert (algorithm.config_class, algorithm.learner_class, algorithm.default_episodes) == expected[name]
        assert algorithm.name == name == algorithm.learner_class.algo and algorithm.summary
        learner = learning.make_learner(task, 4, algorithm.config_class(), seed=0)
        assert isinstance(learner, algorithm.learner_class) and isinstance(learner, learning.Learner)
    with pytest.raises(TypeError):
        learning.make_learner(task, 4, {"gamma": 0.0}, seed=0)


def test_each_configuration_holds_only_its_own_algorithms_fields():
    fields = {name: {f.name for f in dataclasses.fields(a.config_class)} for name, a in learning.ALGORITHMS.items()}
    assert "gamma" not in fields["nfq"] and "gamma" in fields["nfq-mlp"] and "gamma" in fields["nfq-paper"]
    assert not any("network" in f for f in fields.values())
    assert {"rbf_ridge", "objective", "loss_penalty", "explore_goal_fraction"} <= fields["nfq"] - fields["nfq-mlp"]
    assert {"hidden", "hindsight_future", "double_q", "count_bandwidth_mm"} <= fields["nfq-mlp"] - fields["nfq"]
    with pytest.raises(ValueError, match="gamma"):        # the RBF learns the one-step progress: no gamma to set
        learning.config_from_dict("nfq", {"gamma": 0.9})
    MLPLearner(Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0)), 4, MLPConfig(gamma=0.9), seed=0)


def test_config_from_dict_names_unknown_keys_and_round_trips_through_json():
    with pytest.raises(ValueError, match="no_such, other"):
        learning.config_from_dict("nfq-mlp", {"other": 1, "no_such": 2, "gamma": 0.5})
    with pytest.raises(ValueError, match="unknown algorithm"):
        learning.config_from_dict("nfq-rbf", {})
    for name in learning.ALGORITHMS:
        config = learning.config_from_dict(name, FAST[name])
        doc = json.loads(json.dumps(learning.config_to_dict(config)))
        assert learning.config_from_dict(name, doc) == config
    assert learning.config_from_dict("nfq-mlp", {"hidden": [8, 4]}).hidden == (8, 4)


# ---------------------------------------------------------------- the learner sees only the environment
def test_learner_modules_do_not_import_the_plate_model_or_simulator():
    files = sorted((REPO / "chladni_models" / "learning").glob("*.py"))
    assert {p.name for p in files} >= {"__init__.py", "algorithms.py", "base.py", "lattice.py", "loop.py",
                                       "nfq.py", "nfq_mlp.py", "nfq_paper.py", "plan.py", "plan_memory.py"}
    for path in files:
        imported = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                imported |= {("." * node.level) + (node.module or "") + "." + a.name for a in node.names}
        forbidden = {m for m in imported if any(k in m for k in ("plates", "simulation", "PlateModel"))}
        assert not forbidden, f"{path.name} imports {sorted(forbidden)}"


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_training_goes_through_the_environment_api_only(algo, reference0):
    import chladni_models.simulation.env  # noqa: F401

    inner = gymnasium.make("chladni/PlateManipulation-v0", model=reference0, start=[(10, 10)], target=[(20, 10)],
                           tolerance_mm=1.5, max_episode_steps=30, start_mode="box")
    env = OnlyGymAPI(inner)
    task = Task.from_env(env, [(20, 10)], 1.5, start_mm=[(10, 10)])
    cfg = learning.config_from_dict(algo, FAST[algo])
    result = learning.train(env, task, cfg, 2, seed=0, max_plays=30, eval_env=OnlyGymAPI(inner), eval_every=2,
                            eval_rollouts=2, eval_max_plays=30)
    assert set(env.accessed) >= {"reset", "step"}
    assert len(result.learner.data) > 0 and 2 in result.checkpoints
    assert isinstance(result.checkpoints[2], EpisodeSummary) and result.checkpoints[2].max_plays == 30


# ---------------------------------------------------------------- the interaction loop
class LineEnv(gymnasium.Env):
    """Every note moves the particle 1 mm right from (10, 25); the target (13, 25) is reached on the third play."""

    observation_space = gymnasium.spaces.Box(0.0, 50.0, shape=(1, 2), dtype=np.float32)
    action_space = gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.xy = np.array([[10.0, 25.0]])
        return self.xy.astype(np.float32), {}

    def step(self, action):
        self.xy = self.xy + np.array([1.0, 0.0])
        done = bool(np.linalg.norm(self.xy - [13.0, 25.0]) <= 0.5)
        return self.xy.astype(np.float32), 1.0, done, False, {}


@pytest.mark.parametrize(("limit", "arrived"), [(3, True), (2, False)])
def test_rollout_marks_a_last_play_that_also_arrived_terminal_not_truncated(limit, arrived):
    env = gymnasium.wrappers.TimeLimit(LineEnv(), max_episode_steps=limit)   # truncated with terminated at 3
    task = Task(np.array([[13.0, 25.0]]), 0.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    batch, success = learning.run_episode(env, lambda xy: 0, task, max_plays=50, seed=0)
    assert len(batch) == limit and success == arrived
    assert batch.terminal.tolist() == [False] * (limit - 1) + [arrived]
    assert batch.truncated.tolist() == [False] * (limit - 1) + [not arrived]
    # Our own limit ends the episode the same way.
    batch, success = learning.run_episode(LineEnv(), lambda xy: 0, task, max_plays=2, seed=0)
    assert not success and batch.truncated.tolist() == [False, True]


def test_evaluate_summarises_with_the_task_rules():
    task = Task(np.array([[13.0, 25.0]]), 0.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    result = evaluate(LineEnv(), lambda xy: 1, task, rollouts=3, max_plays=5, seed=0)
    summary = result.summary()
    assert isinstance(summary, EpisodeSummary) and summary.max_plays == 5 and summary.rollouts == 3
    assert summary.success_rate == 1.0 and summary.median_plays == 3 and summary.return_60 == 3.0


# ---------------------------------------------------------------- learning
@pytest.mark.parametrize(("algo", "overrides", "episodes"),
                         [("nfq", FAST["nfq"], 8), ("nfq-mlp", FAST["nfq-mlp"], 8),
                          ("nfq-paper", {"lm_iterations": 30}, 12), ("plan", FAST["plan"], 8)])
def test_learner_beats_random_controller_on_toy_task(algo, overrides, episodes):
    result, task = _train_toy(learning.config_from_dict(algo, overrides), episodes=episodes)
    env = DriftEnv(box=False)
    learnt = evaluate(env, lambda xy: result.learner.act(xy, explore=False), task, 10, 60, seed=100)
    rand = _random_return_60(env, task, 10, seed=100)
    assert learnt.return_60.mean() > rand.return_60.mean() + 5.0
    if algo != "nfq-paper":
        assert learnt.success.mean() >= 0.8 > rand.success.mean()


def test_nfq_beats_random_controller_on_a_reference_plate(reference0):
    import chladni_models.simulation.env  # noqa: F401

    kw = {"model": reference0, "start": [(10, 10)], "target": [(25, 10)], "tolerance_mm": 1.5}
    env = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=60, start_mode="box", **kw)
    task = Task.from_env(env, [(25, 10)], 1.5, start_mm=[(10, 10)])
    result = learning.train(env, task, RBFConfig(), 8, seed=0, max_plays=60)
    ev_env = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=60, start_mode="fixed", **kw)
    learnt = evaluate(ev_env, lambda xy: result.learner.act(xy, explore=False), task, 8, 60, seed=5)
    rand = _random_return_60(ev_env, task, 8, seed=5)
    assert learnt.return_60.mean() > rand.return_60.mean() + 2.0


# ---------------------------------------------------------------- seeds
@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_same_seed_same_numbers_different_seed_different(algo):
    cfg = learning.config_from_dict(algo, FAST[algo])
    a, task = _train_toy(cfg, episodes=3, seed=4)
    b, _ = _train_toy(cfg, episodes=3, seed=4)
    c, _ = _train_toy(cfg, episodes=3, seed=5)
    probe = np.random.default_rng(0).uniform(5, 45, (20, 1, 2))
    assert np.array_equal(a.learner.q_values(probe), b.learner.q_values(probe))
    assert not np.array_equal(a.learner.q_values(probe), c.learner.q_values(probe))
    env = DriftEnv(box=False)
    ev = [evaluate(env, lambda xy, r=r: r.learner.act(xy, explore=False), task, 4, 60, seed=9).summary()
          for r in (a, b)]
    np.testing.assert_equal(ev[0].as_dict(), ev[1].as_dict())                # NaN (no arrival) equals NaN
    assert [r.return_ for r in a.log] == [r.return_ for r in b.log]


def _serialised(state) -> bytes:
    """A training state as torch.save writes it: equal bytes for equal tensors, generator states and values."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_a_learner_restored_from_its_training_state_continues_exactly(algo):
    cfg = learning.config_from_dict(algo, FAST[algo])
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    first = learning.make_learner(task, 8, cfg, seed=3)
    env = DriftEnv()
    for episode in range(3):
        batch, _ = learning.run_episode(env, lambda xy: first.act(xy, explore=True), task, 30,
                                        seed=0 if episode == 0 else None)
        first.add_episode(batch)
    saved = _serialised(first.training_state())
    second = learning.make_learner(task, 8, cfg, seed=3)
    second.rng.random(5)                                    # its own draws so far are replaced by the state's
    second.load_training_state(torch.load(io.BytesIO(saved), weights_only=True))
    assert _serialised(second.training_state()) == saved and second.episode == first.episode == 3
    assert len(second.data) == len(first.data) > 0
    for learner in (first, second):                        # the same next plays, fits and draws
        batch, _ = learning.run_episode(DriftEnv(), lambda xy, lr=learner: lr.act(xy, explore=True), task, 30,
                                        seed=11)
        learner.add_episode(batch)
    assert _serialised(second.training_state()) == _serialised(first.training_state())
    assert _serialised(second.state_dict()) == _serialised(first.state_dict())
    # The training state is a copy: training on does not change one taken before.
    assert _serialised(torch.load(io.BytesIO(saved), weights_only=True)) == saved


def test_a_training_state_of_another_algorithm_or_task_is_refused():
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    other = Task(np.array([[40.0, 40.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))   # another RBF grid
    state = learning.make_learner(task, 8, RBFConfig(), seed=0).training_state()
    with pytest.raises(ValueError, match="training state of 'nfq', not of 'nfq-paper'"):
        learning.make_learner(task, 8, learning.PaperConfig(), seed=0).load_training_state(state)
    with pytest.raises(ValueError, match="training state: moment"):
        learning.make_learner(other, 8, RBFConfig(), seed=0).load_training_state(state)
    paper = learning.make_learner(task, 8, learning.PaperConfig(), seed=0).training_state()
    with pytest.raises(ValueError, match="training state: params"):
        learning.make_learner(task, 4, learning.PaperConfig(), seed=0).load_training_state(paper)
    mlp = learning.make_learner(task, 8, MLPConfig(hidden=(4,)), seed=0).training_state()
    with pytest.raises(ValueError, match="training state: "):
        learning.make_learner(task, 8, MLPConfig(hidden=(5,)), seed=0).load_training_state(mlp)


def test_eval_every_0_means_no_evaluation():
    env = DriftEnv()
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    result = learning.train(env, task, RBFConfig(), 3, seed=0, max_plays=20, eval_env=DriftEnv(box=False),
                            eval_every=0)
    assert result.checkpoints == {} and len(result.log) == 3


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_learners_neither_touch_nor_depend_on_torchs_global_generator(algo):
    cfg = learning.config_from_dict(algo, FAST[algo])
    torch.manual_seed(0)
    state = torch.get_rng_state()
    a, _ = _train_toy(cfg, episodes=2, seed=4)
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(123)
    b, _ = _train_toy(cfg, episodes=2, seed=4)
    for key, value in a.learner.state_dict().items():
        assert torch.equal(value, b.learner.state_dict()[key]), key


def test_mlp_initial_weights_and_mini_batches_come_from_two_streams_seeded_with_the_seed():
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    learner = MLPLearner(task, 8, MLPConfig(hidden=(4,), ensemble=1), seed=7)
    fan_in = learner.net.weights[0].shape[1]
    init = torch.Generator().manual_seed(7)
    first = torch.empty(1, fan_in, 4).uniform_(-1 / np.sqrt(fan_in), 1 / np.sqrt(fan_in), generator=init)
    assert torch.equal(learner.net.weights[0].detach(), first.double())       # drawn in float32, kept in float64
    # The mini-batches have their own generator, seeded with the seed and untouched by the initialisation.
    assert torch.equal(learner.generator.get_state(), torch.Generator().manual_seed(7).get_state())


def test_hindsight_relabelling_recomputes_rewards_and_success():
    task = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
    learner = MLPLearner(task, 8, MLPConfig(hindsight_future=2, hindsight_random=1), seed=0)
    s = np.array([[[10.0, 25.0]], [[11.0, 25.0]], [[12.0, 25.0]]])
    s2 = s + np.array([1.0, 0.0])
    ep = learning.Transitions(s, np.zeros(3, np.int64), np.ones(3), s2, np.zeros(3, bool), np.array([0, 0, 1], bool),
                              np.broadcast_to(task.target_mm, (3, 1, 2)).copy())
    out = learner.relabel(ep)
    assert len(out) == 3 * 4
    assert np.allclose(out.reward, progress_reward(out.state_mm, out.next_state_mm, out.goal_mm), rtol=0, atol=1e-12)
    hit = reached(out.next_state_mm, out.goal_mm, 1.5)
    assert np.array_equal(out.terminal[3:], hit[3:])
    # A copy whose goal is its own next position is reached: terminal and not truncated.
    own = np.all(out.goal_mm == out.next_state_mm, axis=(1, 2))
    assert own[3:].any() and np.all(out.terminal[own]) and not np.any(out.truncated[own])
    assert np.all(out.truncated[3:] <= np.tile(ep.truncated, 3))


# ---------------------------------------------------------------- the rbf network (default nfq)
def _field(xy):
    """A smooth 2-note test field, (n, 2) mm -> (n, 2, 2) mm: note 0 swirls, note 1 pushes right and down."""
    x, y = xy[:, 0] / 50.0, xy[:, 1] / 50.0
    f0 = np.stack([np.sin(np.pi * y), -np.sin(np.pi * x)], axis=1) * 0.5
    f1 = np.stack([0.3 + 0.2 * x, 0.1 * y], axis=1)
    return np.stack([f0, f1], axis=1)


def _one_particle_task():
    return Task(np.array([[35.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[15.0, 25.0]]))


def _two_particle_task():
    return Task(np.array([[35.0, 15.0], [35.0, 35.0]]), 2.0, (50.0, 50.0), np.array([[15.0, 15.0], [15.0, 35.0]]))


def _one_particle_plays(rng, n, n_notes):
    """n plays of notes 0..n_notes-1 at positions uniform in the band x 10-40, y 20-30 mm: xy (n, 1, 2), notes."""
    return rng.uniform([10, 20], [40, 30], (n, 1, 2)), rng.integers(n_notes, size=n)


def _two_particle_plays(rng, n):
    """n plays of notes 0-1 with particles in the upper and lower band, moved by :func:`_field`: xy, notes, next."""
    xy = np.stack([rng.uniform([10, 10], [40, 20], (n, 2)), rng.uniform([10, 30], [40, 40], (n, 2))], 1)
    action = rng.integers(2, size=n)
    move = np.stack([_field(xy[:, k])[np.arange(n), action] for k in range(2)], 1)
    return xy, action, xy + move


def test_rbf_network_learns_each_notes_move_and_q_is_the_move_towards_the_goal():
    task = _one_particle_task()
    net = RBFNetwork(task, 2, RBFConfig(rbf_ridge=1e-3))
    rng = np.random.default_rng(0)
    xy, action = _one_particle_plays(rng, 3000, 2)
    move = _field(xy[:, 0])[np.arange(3000), action][:, None] + 0.05 * rng.standard_normal((3000, 1, 2))
    # Added in three batches: the normal equations accumulate, as after three episodes.
    for part in np.array_split(np.arange(3000), 3):
        net.add(xy[part], action[part], (xy + move)[part])
    probe = rng.uniform([15, 22], [35, 28], (200, 1, 2))
    learnt = net.moves(probe)[:, 0]                                   # (200, 2 notes, 2)
    assert np.abs(learnt - _field(probe[:, 0])).max() < 0.05
    goal = rng.uniform(0, 50, (200, 1, 2))
    unit = (goal - probe) / np.linalg.norm(goal - probe, axis=-1, keepdims=True)
    assert np.allclose(net.q(probe, goal), np.einsum("nak,nk->na", learnt, unit[:, 0]))
    assert list(net.plays) == list(np.bincount(action))


def test_rbf_network_shares_one_field_between_particles_and_never_played_notes_do_not_move():
    task = _two_particle_task()
    net = RBFNetwork(task, 3, RBFConfig(rbf_ridge=1e-3))
    rng = np.random.default_rng(1)
    xy, action, after = _two_particle_plays(rng, 1500)               # note 2 is never played
    net.add(xy, action, after)
    assert net.plays[0] + net.plays[1] == 3000 and net.plays[2] == 0  # each particle's move is one sample
    probe = np.array([[[20.0, 15.0], [30.0, 35.0]]])
    learnt = net.moves(probe)[0]                                      # (P, A, 2)
    assert np.abs(learnt[:, :2] - np.stack([_field(probe[0, k:k + 1])[0] for k in range(2)])).max() < 0.05
    assert np.all(learnt[:, 2] == 0) and np.all(net.q(probe, task.target_mm[None])[:, 2] == 0)


def test_rbf_network_woodbury_updates_match_a_direct_solve():
    task = _one_particle_task()
    net = RBFNetwork(task, 3, RBFConfig())
    rng = np.random.default_rng(2)
    xy, action = _one_particle_plays(rng, 600, 3)
    move = rng.normal(0.0, 0.3, (600, 1, 2))
    for part in np.array_split(np.arange(600), 6):
        net.add(xy[part], action[part], (xy + move)[part])
    phi = net.features(xy)
    for a in range(3):
        pa = phi[action == a]
        direct = np.linalg.solve(pa.T @ pa + net.ridge * np.eye(pa.shape[1]), pa.T @ move[action == a, 0])
        assert np.allclose(net.weights[a].numpy()[:, :2], direct, atol=1e-8)


def test_rbf_squared_distance_objective_is_the_expected_decrease_of_squared_distances():
    task = _two_particle_task()
    net = RBFNetwork(task, 2, RBFConfig())                  # auto: squared_distance for two particles
    assert net.objective == "squared_distance"
    rng = np.random.default_rng(3)
    xy, action, after = _two_particle_plays(rng, 800)
    net.add(xy, action, after)
    probe = xy[:5]
    goal = np.broadcast_to(task.target_mm, probe.shape)
    after = probe[:, :, None] + net.moves(probe)                     # (n, P, A, 2)
    expected = (((probe - goal) ** 2).sum(-1)[:, :, None] - ((after - goal[:, :, None]) ** 2).sum(-1)).sum(1)
    assert np.allclose(net.q(probe, goal), expected)
    # One particle: the reward itself (the move projected on the unit vector to the goal).
    one = RBFNetwork(Task(task.target_mm[:1], 2.0, (50.0, 50.0), task.start_mm[:1]), 2, RBFConfig())
    assert one.objective == "progress"


def test_rbf_learns_which_notes_lose_the_particle_and_avoids_them():
    """Note 0 moves right fast but loses the particle right of x = 25 mm; note 1 moves right slowly, safely."""
    task = _one_particle_task()
    net = RBFNetwork(task, 2, RBFConfig())
    xy, action = _one_particle_plays(np.random.default_rng(4), 2000, 2)
    lost = (action == 0) & (xy[:, 0, 0] > 25)
    move = np.where(action[:, None, None] == 0, [[1.0, 0.0]], [[0.3, 0.0]])
    net.add(xy, action, np.where(lost[:, None, None], xy, xy + move), lost)
    left, right = np.array([[[15.0, 25.0]]]), np.array([[[30.0, 25.0]]])
    goal = task.target_mm[None]
    assert net.loss_risk(right)[0, 0] > 0.8 and net.loss_risk(left)[0, 0] < 0.1
    assert net.loss_risk(right)[0, 1] < 0.1
    assert net.q(left, goal)[0].argmax() == 0 and net.q(right, goal)[0].argmax() == 1


def _learner_that_knows_the_drift_notes(config):
    """An nfq learner on the one-particle task after one episode of plays of 4 notes: right, left, down, up 1 mm."""
    task = _one_particle_task()
    learner = RBFLearner(task, 4, config, seed=0)
    n = 2000
    xy, action = _one_particle_plays(np.random.default_rng(3), n, 4)
    after = xy + DriftEnv.MOVES[action][:, None]
    goal = np.broadcast_to(task.target_mm, xy.shape).copy()
    learner.add_episode(learning.Transitions(xy, action, progress_reward(xy, after, goal), after,
                                        np.zeros(n, bool), np.zeros(n, bool), goal))
    return learner


def test_goal_directed_exploration_steers_towards_goals_in_the_manipulation_box():
    quiet = {"epsilon_start": 0.0, "epsilon_end": 0.0, "rbf_ridge": 1e-3}
    explorer = _learner_that_knows_the_drift_notes(RBFConfig(explore_goal_fraction=1.0, explore_goal_steps=3,
                                                                 **quiet))
    here = np.array([[25.0, 25.0]])                                  # target (35, 25): note 0 (right) is best
    notes = np.array([explorer.act(here, explore=True) for _ in range(300)])
    # Goals drawn in the box around start (15, 25) and target plus 5 mm (x 10-40, y 20-30): every direction is
    # wanted at times, left as often as right (the box is centred here), up and down less often.
    counts = np.bincount(notes, minlength=4)
    assert np.all(counts > 0) and abs(counts[0] - counts[1]) < 0.25 * 300
    assert np.count_nonzero(np.diff(notes)) <= 300 // 3               # one goal per stretch of 3 plays
    assert explorer.act(here, explore=False) == 0                    # the greedy policy serves the task's target
    plain = _learner_that_knows_the_drift_notes(RBFConfig(explore_goal_fraction=0.0, **quiet))
    assert {plain.act(here, explore=True) for _ in range(50)} == {0}
