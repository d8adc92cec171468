"""Is the plate the model? The monitor raises no alarm on the model's own plate and on a model fitted from it,
and raises it within a few tens of plays on another plate."""

from __future__ import annotations

import numpy as np
import pytest

from chladni_models.plates.reference import reference_plate
from chladni_models.rig.mismatch import MISMATCH_THRESHOLD, MismatchMonitor, MonitoredRig
from chladni_models.simulation.controllers import GreedyController
from chladni_models.simulation.env import SimulatedRig
from chladni_models.simulation.simulator import Simulator

TARGET = np.array([[40.0, 10.0]])


@pytest.fixture(scope="module")
def plates():
    return reference_plate(0, grid=31), reference_plate(3, grid=31)


def _greedy_on(truth, model, seed: int, plays: int = 120) -> MismatchMonitor:
    """Greedy on ``model`` playing the simulated plate ``truth`` through a monitored seam."""
    rig = MonitoredRig(SimulatedRig(Simulator(truth)), MismatchMonitor(model), "model")
    xy = rig.reset(np.array([[10.0, 10.0]]), np.random.default_rng(seed))
    greedy, rng = GreedyController(model, TARGET), np.random.default_rng(seed)
    for _ in range(plays):
        xy, off = rig.play(int(greedy.act(xy[None], rng)[0]))
        if off.any():
            break
    return rig.monitor


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_model_s_own_plate_raises_no_alarm(plates, seed):
    truth, _ = plates
    monitor = _greedy_on(truth, truth, seed)
    assert not monitor.mismatch and monitor.plays >= 60
    assert monitor.variance_ratio < 3, monitor.summary()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_another_plate_is_noticed_within_a_few_tens_of_plays(plates, seed, caplog):
    truth, other = plates
    with caplog.at_level("WARNING", logger="chladni_models.rig.mismatch"):
        monitor = _greedy_on(truth, other, seed)
    assert monitor.mismatch and monitor.alarm_play <= 40, monitor.summary()
    assert monitor.variance_ratio > MISMATCH_THRESHOLD
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and warnings[0].startswith("the plate does not behave like the model model")


def test_the_monitor_can_stop_the_session(plates):
    from chladni_models.core.errors import InputError

    truth, other = plates
    rig = MonitoredRig(SimulatedRig(Simulator(truth)), MismatchMonitor(other), "other.parquet", stop=True)
    xy = rig.reset(np.array([[10.0, 10.0]]), np.random.default_rng(0))
    greedy, rng = GreedyController(other, TARGET), np.random.default_rng(0)
    with pytest.raises(InputError, match=r"other.parquet: .*stopped \(--stop-on-mismatch\)"):
        for _ in range(200):
            xy, _ = rig.play(int(greedy.act(xy[None], rng)[0]))
    assert rig.monitor.alarm_play is not None


def test_a_particle_not_seen_or_off_the_model_is_left_out(plates):
    truth, _ = plates
    monitor = MismatchMonitor(truth, min_plays=1)
    before = np.array([[10.0, 10.0], [60.0, 10.0]])  # the second is off the plate: no prediction
    after = before + np.array([[5.0, 5.0], [0.0, 0.0]])
    assert monitor.observe(before, 0, after, valid=np.array([False, True])) is False
    assert monitor.plays == 1 and np.isnan(monitor.variance_ratio)
