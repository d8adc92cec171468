"""Reference controllers that set the yardstick for learners: random, greedy on the mean field, and the DP optimum.

Every controller has ``act(xy_mm, rng) -> notes``: positions of a batch of plates ``(B, P, 2)`` in mm in, one
note index per plate ``(B,)`` out. :func:`chladni_models.simulation.rollout.rollout` runs a controller on a batch of
simulated plates.

- :class:`RandomController` plays a uniformly random note.
- :class:`GreedyController` knows the mean field and plays the note that minimises the summed squared
  distance of the particles to their targets after one play (for one particle: the largest progress).
- :class:`~chladni_models.simulation.dp.DPController` (one particle) knows the whole model, noise included
  (:mod:`.dp`).

:func:`make_controller` builds any of them by name.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Protocol

import numpy as np

from chladni_models.core.task import (
    TOLERANCE_MM,
    distance_to_target,
)
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.dp import DPController
from chladni_models.simulation.simulator import Simulator, load_model

__all__ = ["CONTROLLERS", "Controller", "GreedyController", "RandomController", "make_controller"]

logger = logging.getLogger(__name__)

#: Names accepted by :func:`make_controller` (and ``chladni simulate --controller``).
CONTROLLERS = ("random", "greedy", "dp")


class Controller(Protocol):
    """Anything that picks one note per plate from the particle positions."""

    def act(self, xy_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Note index (B,) for each plate, given positions (B, P, 2) in mm."""
        ...


class RandomController:
    """Plays a uniformly random note.

    Parameters
    ----------
    n_notes : int
        Number of notes to choose from.
    """

    def __init__(self, n_notes: int) -> None:
        self.n_notes = int(n_notes)

    def act(self, xy_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Random notes (B,) for positions (B, P, 2)."""
        return rng.integers(0, self.n_notes, np.shape(xy_mm)[0])


class GreedyController:
    """Plays the note whose mean field brings the particles closest to their targets in one play.

    Minimises the summed squared distance to the targets after one play, among the notes whose mean move keeps
    every particle on the plate (all notes when none does).

    Parameters
    ----------
    model : PlateModel, path or Simulator
        The plate model (its mean field is all the controller uses).
    target_mm : array (P, 2)
        Target of each particle, mm.
    """

    def __init__(self, model: PlateModel | str | os.PathLike[str] | Simulator, target_mm: Any) -> None:
        self.simulator = model if isinstance(model, Simulator) else Simulator(model, noise="none",
                                                                              dtype=np.float64)
        self.target_mm = np.asarray(target_mm, dtype=float).reshape(-1, 2)
        self.n_notes = self.simulator.n_notes

    def act(self, xy_mm: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Greedy notes (B,) for positions (B, P, 2)."""
        xy = np.asarray(xy_mm, dtype=float)
        b, p = xy.shape[0], xy.shape[1]
        k = self.n_notes
        cand = np.broadcast_to(xy[:, None], (b, k, p, 2))
        notes = np.broadcast_to(np.arange(k), (b, k))
        mean_xy, off = self.simulator.expected_positions(cand, notes)
        score = (distance_to_target(mean_xy, self.target_mm) ** 2).sum(-1)
        safe = np.where(off.any(-1), np.inf, score)
        score = np.where(np.isfinite(safe).any(-1, keepdims=True), safe, score)
        score = np.where(np.isnan(score), np.inf, score)
        return score.argmin(-1)


def make_controller(name: str, model: PlateModel | str | os.PathLike[str], target_mm: Any,
                    tolerance_mm: float = TOLERANCE_MM, **options: Any) -> Any:
    """Build a reference controller by name (``"random"``, ``"greedy"`` or ``"dp"``)."""
    model = load_model(model)
    if name == "random":
        return RandomController(model.n_notes)
    if name == "greedy":
        return GreedyController(model, target_mm)
    if name == "dp":
        target = np.asarray(target_mm, dtype=float).reshape(-1, 2)
        if target.shape[0] != 1:
            raise ValueError("the dp controller moves one particle; give one target")
        return DPController(model, target[0], tolerance_mm=tolerance_mm, **options)
    raise ValueError(f"unknown controller {name!r} (expected one of {', '.join(CONTROLLERS)})")


