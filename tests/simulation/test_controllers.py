"""Reference controllers (random, greedy, DP optimum), batched rollouts and the `chladni simulate` command."""

from __future__ import annotations

import json
from typing import ClassVar

import numpy as np
import pandas as pd
import pytest

from chladni_models import PlateModel
from chladni_models.plates.reference import reference_plate
from chladni_models.simulation.controllers import GreedyController, RandomController, make_controller
from chladni_models.simulation.dp import DPController
from chladni_models.simulation.rollout import rollout
from chladni_models.simulation.simulator import Simulator
from pipelines.cli import main

START, TARGET, TOL = (10.0, 10.0), (40.0, 10.0), 1.5


def line_model() -> PlateModel:
    """Note 0 moves every particle 1 mm right, note 1 1 mm left, without noise."""
    xs = np.linspace(0.0, 50.0, 11)
    shape = (2, 11, 11)
    sign = np.array([1.0, -1.0])[:, None, None]
    return PlateModel(xs, xs, np.full(shape, 1.0) * sign, np.zeros(shape), np.zeros(shape), np.zeros(shape))


@pytest.fixture(scope="module")
def plates():
    return {seed: reference_plate(seed) for seed in (0, 1)}


@pytest.fixture(scope="module")
def dp0(plates):
    return DPController(plates[0], TARGET, TOL, grid=101)


def test_dp_value_is_exact_on_a_known_plate():
    dp = DPController(line_model(), (40.0, 25.0), 1.5, grid=201)
    assert dp.value.shape == (201, 201) and dp.policy.shape == (201, 201)
    row = 100  # y = 25 mm
    assert dp.value[row, 40] == pytest.approx(29.0, abs=1e-6)  # x = 10 mm: 10 + 29 = 39, within 1.5 mm
    assert dp.value[row, 180] == pytest.approx(4.0, abs=1e-6)  # x = 45 mm: 45 - 4 = 41
    assert dp.value[row, 160] == 0.0 and dp.policy[row, 160] == -1
    assert dp.policy[row, 40] == 0 and dp.policy[row, 180] == 1
    # Near the left edge playing note 1 loses the particle: the policy never does.
    assert np.all(dp.policy[row, :150] == 0)
    # Off the target's row the target is out of reach: the cheapest end is losing the particle.
    assert dp.value[0, 100] > dp.loss_cost
    np.testing.assert_array_equal(dp.act(np.array([[[5.0, 25.0]], [[48.0, 25.0]]])), [0, 1])


class RecordingBar:
    """Stands in for tqdm: records how each bar was made, what it counted and what it showed."""

    made: ClassVar[list[RecordingBar]] = []

    def __init__(self, iterable=None, **options) -> None:
        self.iterable, self.options, self.counted, self.postfix, self.closed = iterable, options, 0, "", False
        RecordingBar.made.append(self)

    def __iter__(self):
        for item in self.iterable:
            self.counted += 1
            yield item

    def set_postfix_str(self, text, refresh=True) -> None:
        self.postfix = text

    def close(self) -> None:
        self.closed = True


@pytest.mark.parametrize("progress", [True, False])
def test_dp_shows_progress_while_it_solves(monkeypatch, progress):
    import tqdm

    monkeypatch.setattr(tqdm, "tqdm", RecordingBar)
    RecordingBar.made = []
    dp = DPController(line_model(), (40.0, 25.0), 1.5, grid=41, progress=progress)
    bars = {bar.options["desc"]: bar for bar in RecordingBar.made}
    assert set(bars) == {"dp transitions", "dp solve"}
    solve = bars["dp solve"]
    # Shown unless asked not to (a bar on a terminal, a line every 15 s in a log: core.progress).
    assert (solve.options.get("disable") is True) is (not progress)
    assert solve.counted == dp.iterations >= 2 and solve.closed
    assert solve.postfix == f"residual {dp.residual:.3g} plays (stops below 0.001)"


def test_dp_value_decreases_along_its_own_policy(dp0, plates):
    value = dp0._value_flat
    s = value.size
    arange = np.arange(s)
    free = (dp0.policy.ravel() >= 0) & (value < 100)
    rows = dp0.policy.ravel().clip(0) * s + arange
    expected_next = dp0._matrix[rows] @ value
    # Bellman consistency: one play costs at least one step, so the expected value after it drops by >= 1.
    assert free.sum() > 0.8 * s
    np.testing.assert_array_less(expected_next[free], value[free] - 1 + 1e-2)
    # And along simulated rollouts the mean remaining value falls by about one per play.
    sim = Simulator(plates[0], seed=4)
    result = rollout(sim, dp0, np.tile(START, (200, 1, 1)), [TARGET], TOL, 300)
    v = np.array([np.nanmean(dp0.value_at(result.positions_mm[t, :, 0])) for t in (0, 10, 20, 30)])
    assert np.all(np.diff(v) < -5)
    assert v[0] - v[3] == pytest.approx(30, rel=0.25)
    ok = result.plays[result.success]
    assert result.success.mean() >= 0.95
    assert np.mean(ok) == pytest.approx(v[0], rel=0.2)


@pytest.mark.parametrize("seed", [0, 1])
def test_greedy_and_dp_reach_the_target_on_reference_plates(plates, dp0, seed):
    model = plates[seed]
    dp = dp0 if seed == 0 else DPController(model, TARGET, TOL, grid=101)
    sim = Simulator(model, seed=seed)
    start = np.tile(START, (40, 1, 1))
    greedy = rollout(sim, GreedyController(model, [TARGET]), start, [TARGET], TOL, 300)
    best = rollout(sim, dp, start, [TARGET], TOL, 300)
    assert greedy.success.mean() >= 0.9 and best.success.mean() >= 0.9
    final = best.positions_mm[best.plays[0], 0, 0]
    assert np.hypot(*(final - TARGET)) <= TOL
    # The optimum for the model is not beaten by the one-step greedy rule.
    assert best.plays[best.success].mean() <= greedy.plays[greedy.success].mean()


def test_greedy_moves_several_particles_towards_their_targets(plates):
    target = np.array([(40.0, 10.0), (15.0, 40.0)])
    start = np.tile([(10.0, 10.0), (35.0, 30.0)], (20, 1, 1))
    result = rollout(Simulator(plates[0], seed=0), GreedyController(plates[0], target), start, target, 1.5, 40)
    dist0 = np.linalg.norm(start - target, axis=-1).sum(-1)
    dist = np.linalg.norm(result.positions_mm[-1] - target, axis=-1).sum(-1)
    assert np.all(dist < dist0) and result.rewards.sum(0).mean() > 0


def test_random_controller_plays_valid_reproducible_notes():
    c = RandomController(52)
    a = c.act(np.zeros((100, 1, 2)), np.random.default_rng(3))
    b = c.act(np.zeros((100, 1, 2)), np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert a.min() >= 0 and a.max() <= 51 and len(np.unique(a)) > 30


class ConstantController:
    """Always plays the same note."""

    def __init__(self, note: int) -> None:
        self.note = note

    def act(self, xy_mm, rng=None):
        return np.full(len(xy_mm), self.note)


def test_rollout_keeps_a_particle_lost_in_a_cell_without_data_where_it_was():
    model = line_model()
    model.fields["dx_mm"][0, 5, 7] = np.nan                     # node (35, 25) mm has no data for note 0
    start = np.array([[[25.5, 25.0]], [[10.0, 10.0]]])
    res = rollout(Simulator(model, seed=0), ConstantController(0), start, [(45.0, 25.0)], 1.5, max_plays=40)
    assert res.lost[0] and not res.success[0]
    assert np.all(np.isfinite(res.rewards)) and np.all(np.isfinite(res.positions_mm))
    last = res.positions_mm[res.plays[0], 0, 0]
    assert last[0] < 35.0 and res.rewards[res.plays[0] - 1, 0] == 0.0    # last known position, no progress
    assert res.plays[1] == 40 and not res.lost[1]              # the other plate, far from the hole, runs on


def test_make_controller_by_name(plates):
    assert isinstance(make_controller("random", plates[0], [TARGET]), RandomController)
    assert isinstance(make_controller("greedy", plates[0], [TARGET]), GreedyController)
    with pytest.raises(ValueError, match="one particle"):
        make_controller("dp", plates[0], [TARGET, START])
    with pytest.raises(ValueError, match="unknown"):
        make_controller("nfq", plates[0], [TARGET])


def test_real_plate_greedy_reaches_the_lab_target(real_model):
    result = rollout(Simulator(real_model, seed=0), GreedyController(real_model, [TARGET]),
                     np.tile(START, (50, 1, 1)), [TARGET], TOL, 300)
    assert result.success.mean() >= 0.9
    assert 30 <= np.median(result.plays[result.success]) <= 200


def test_simulate_cli_end_to_end(tmp_path, capsys, plates):
    plate = tmp_path / "plate.parquet"
    plates[0].write(plate)
    out = tmp_path / "traj.parquet"
    args = ["simulate", "--model", str(plate), "--controller", "greedy", "--start", "10,10", "--target", "40,10",
            "--rollouts", "8", "--seed", "3", "--json", "--out", str(out)]
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out)
    for key in ("success_rate", "median_plays", "return_60", "plays_q25", "plays_q75", "lost_rate"):
        assert key in first
    assert first["success_rate"] >= 0.75 and first["return_60"] > 10
    frame = pd.read_parquet(out)
    assert list(frame.columns) == ["rollout", "step", "particle", "x_mm", "y_mm", "note", "reward", "success",
                                   "lost"]
    assert frame["rollout"].nunique() == 8
    last = frame.groupby("rollout").tail(1)
    assert (last["note"] == -1).all() and last["reward"].isna().all()
    assert main(args) == 0
    second = json.loads(capsys.readouterr().out)
    timing = ("controller_setup_s", "rollout_s")
    assert {k: v for k, v in second.items() if k not in timing} == {k: v for k, v in first.items()
                                                                     if k not in timing}
    assert main([*args[:-5], "--seed", "4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["return_60"] != first["return_60"]
    assert main(["simulate", "--model", str(plate), "--controller", "random", "--start", "10,10;20,20",
                 "--target", "40,10;30,30", "--rollouts", "4", "--max-plays", "20", "--start-mode", "box"]) == 0
    assert "rollouts" in capsys.readouterr().out


def test_simulate_cli_bad_input_exits_2(tmp_path, capsys, plates):
    plate = tmp_path / "plate.parquet"
    plates[0].write(plate)
    base = ["simulate", "--model", str(plate), "--start", "10,10", "--target", "40,10"]
    assert main(["simulate", "--model", str(tmp_path / "none.parquet"), "--start", "1,1", "--target", "2,2"]) == 2
    assert main([*base[:3], "--start", "10,10;1,1", "--target", "40,10"]) == 2
    assert main([*base[:3], "--controller", "dp", "--start", "1,1;2,2", "--target", "2,2;3,3"]) == 2
    assert main([*base[:3], "--start", "60,10", "--target", "40,10"]) == 2
    assert main([*base, "--rollouts", "0"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error:") == 5


@pytest.mark.slow
def test_real_plate_dp_on_the_full_lattice(real_model):
    dp = DPController(real_model, TARGET, TOL, grid=201)
    start = np.tile(START, (200, 1, 1))
    best = rollout(Simulator(real_model, seed=1), dp, start, [TARGET], TOL, 300)
    greedy = rollout(Simulator(real_model, seed=1), GreedyController(real_model, [TARGET]), start, [TARGET],
                     TOL, 300)
    assert best.success.mean() >= 0.95
    assert best.plays[best.success].mean() <= greedy.plays[greedy.success].mean()
    assert best.plays[best.success].mean() == pytest.approx(float(dp.value_at(np.array(START))), rel=0.1)


def test_dp_stencil_is_the_expected_hat_weight_of_the_noisy_successor():
    from chladni_models.simulation.dp import _axis_weights

    rng = np.random.default_rng(0)
    h = 0.25
    for mu, sigma in ((10.1, 0.02), (0.1, 0.1), (0.0, 0.05), (49.9, 0.08), (50.05, 0.05), (30.13, 0.07)):
        idx, w, p_in = _axis_weights(np.array([mu]), np.array([sigma]), 201, 50.0)
        x = rng.normal(mu, sigma, 400_000)
        on = (x >= 0) & (x <= 50)
        assert p_in[0] == pytest.approx(on.mean(), abs=5 * np.sqrt(0.25 / x.size))
        assert w[0].sum() == pytest.approx(p_in[0], rel=1e-9)
        for node in np.unique(idx[0]):
            hat = np.clip(1 - np.abs(x - node * h) / h, 0, None) * on
            # 5 standard errors, plus the weight a sample of this size cannot resolve (tails).
            assert w[0][idx[0] == node].sum() == pytest.approx(hat.mean(), abs=5 * hat.std() / np.sqrt(x.size)
                                                               + 5 / x.size)
