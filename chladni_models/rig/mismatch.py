"""Is the plate the model? Each observed play against the model's predicted move and spread.

When a controller plans on a plate model on a rig, every play tests the model: a particle at ``xy`` moved by
``d`` when the note was played, and the model predicts the mean move ``mu`` and the per-axis spread ``sigma`` of
that note there. On a plate that behaves like its model the standardised residuals ``z = (d - mu) / sigma`` have
variance 1 per axis (a little more with the tracker's localisation error, which ``floor_mm`` adds to ``sigma``).
:class:`MismatchMonitor` estimates that variance robustly over the last ``window`` plays, as the median of
``z**2`` over the median of a chi-squared variable of one degree of freedom (0.455), so that a swapped identity or
a lost ball does not raise it, and raises the alarm once it exceeds ``threshold`` after at least ``min_plays``
plays. :class:`MonitoredRig` puts a monitor between a controller and a rig (the
:class:`~chladni_models.simulation.env.Rig` seam): one warning line at the alarm, a summary for the session's
JSON, and optionally a stop.
"""

from __future__ import annotations

import collections
import logging
from typing import Any

import numpy as np

from chladni_models.core.errors import InputError
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.simulator import Simulator

__all__ = ["MISMATCH_THRESHOLD", "MismatchMonitor", "MonitoredRig"]

logger = logging.getLogger(__name__)

#: Variance of the standardised residuals above which the plate is not the model (its spread off by a factor of
#: 3, or its mean moves off by 3 spreads): well above what a model fitted from the plate's own footage gives, well
#: below another plate's (docs/rig.md, "Is the plate the model?").
MISMATCH_THRESHOLD = 10.0
#: Median of a chi-squared variable of one degree of freedom: median(z**2) of standard normal residuals.
_CHI2_MEDIAN = 0.4549364231195724


class MismatchMonitor:
    """Compare observed plays with a plate model's predictions.

    Parameters
    ----------
    model : PlateModel
        The model the controller plans on.
    window : int
        Plays the variance is estimated over (the latest).
    threshold : float
        The alarm's variance of the standardised residuals.
    min_plays : int
        Plays before any alarm.
    floor_mm : float
        Localisation error of the tracker, mm, added in quadrature to the model's spread.
    """

    def __init__(self, model: PlateModel, *, window: int = 30, threshold: float = MISMATCH_THRESHOLD,
                 min_plays: int = 10, floor_mm: float = 0.01) -> None:
        if window < 1 or min_plays < 1:
            raise ValueError(f"window and min_plays must be at least 1, got {window} and {min_plays}")
        if not threshold > 1:
            raise ValueError(f"threshold must be above 1, got {threshold}")
        self.model = model
        self.window, self.threshold = int(window), float(threshold)
        self.min_plays, self.floor_mm = int(min_plays), float(floor_mm)
        self._predict = Simulator(model, noise="none", dtype=np.float64)
        self._terms: collections.deque[np.ndarray] = collections.deque(maxlen=self.window)
        self.plays = 0
        self.variance_ratio = float("nan")
        self.alarm_play: int | None = None

    @property
    def mismatch(self) -> bool:
        """The alarm has been raised (it stays raised)."""
        return self.alarm_play is not None

    def observe(self, xy_before_mm: np.ndarray, note: int, xy_after_mm: np.ndarray,
                valid: np.ndarray | None = None) -> bool:
        """Add one play of ``note`` that took the particles from ``xy_before_mm`` to ``xy_after_mm`` ((P, 2) mm;
        ``valid`` (P,) marks the particles seen both times); returns whether the alarm is raised now."""
        before = np.asarray(xy_before_mm, float).reshape(-1, 2)
        after = np.asarray(xy_after_mm, float).reshape(-1, 2)
        mean = self._predict.mean_displacement(before, int(note))
        spread = np.hypot(self._predict.noise_std(before, int(note)), self.floor_mm)
        z = (after - before - mean) / spread
        keep = np.isfinite(z).all(axis=1)
        if valid is not None:
            keep &= np.asarray(valid, bool).reshape(-1)
        self._terms.append((z[keep] ** 2).ravel())
        self.plays += 1
        terms = np.concatenate(list(self._terms))
        if terms.size:
            self.variance_ratio = float(np.median(terms) / _CHI2_MEDIAN)
        if (self.alarm_play is None and self.plays >= self.min_plays and terms.size
                and self.variance_ratio > self.threshold):
            self.alarm_play = self.plays
            return True
        return False

    def summary(self) -> dict[str, Any]:
        """What the session's JSON records: plays checked, the last variance ratio, the threshold, whether and
        when the alarm was raised."""
        ratio = self.variance_ratio
        return {"plays_checked": self.plays, "variance_ratio": round(ratio, 3) if np.isfinite(ratio) else None,
                "threshold": self.threshold, "window": self.window, "mismatch": self.mismatch,
                "first_alarm_play": self.alarm_play}


class MonitoredRig:
    """A :class:`~chladni_models.simulation.env.Rig` whose plays are checked against a model.

    Parameters
    ----------
    rig : Rig
        The rig played.
    monitor : MismatchMonitor
    name : str
        How the warning names the model.
    stop : bool
        Stop the session at the alarm (an :class:`InputError`: exit code 2, the session kept to the last play).
    """

    def __init__(self, rig: Any, monitor: MismatchMonitor, name: str, stop: bool = False) -> None:
        self.rig, self.monitor, self.name, self.stop = rig, monitor, name, bool(stop)
        self.n_notes, self.plate_size_mm = rig.n_notes, rig.plate_size_mm
        self._xy: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:  # latencies, session, state...: the rig's own
        if name == "rig":  # not set yet (a copy being made): no recursion
            raise AttributeError(name)
        return getattr(self.rig, name)

    def reset(self, xy_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        self._xy = np.asarray(self.rig.reset(xy_mm, rng), float).reshape(-1, 2)
        return self._xy.copy()

    def play(self, note: int) -> tuple[np.ndarray, np.ndarray]:
        before = self._xy
        after, off = self.rig.play(note)
        after = np.asarray(after, float).reshape(-1, 2)
        self._xy = after
        if before is not None and self.monitor.observe(before, note, after, ~np.asarray(off, bool).reshape(-1)):
            m = self.monitor
            message = (f"the plate does not behave like the model {self.name}: over the last {m.window} plays the "
                       f"observed moves vary {m.variance_ratio:.1f}x the model's spread (alarm above "
                       f"{m.threshold:g}x) after {m.plays} plays")
            if self.stop:
                raise InputError(None, f"{message}: stopped (--stop-on-mismatch)")
            logger.warning("%s", message)
        return after.copy(), off
