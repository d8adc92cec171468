"""The published programmable-assembly controller (Kopitca, Latifi and Zhou, Science Advances 2021) and a rollout.

:class:`AcoShapeController` (``chladni assemble --controller acoshape``) chooses each play as the paper describes:
place the target points on the particles from 16 starting rotations (:func:`.alignment.feasible_rotations`), keep those
within 5 % of the best cost, predict every note's outcome with the mean field, re-align each kept placement to the
predicted positions by Kabsch, and play the note with the lowest predicted sum of squared distances (a random note
when none lowers it). Particles farther from their targets than ``drop_factor`` times the mean distance are dropped
from the shape (:func:`drop_strays`) and the targets are re-placed for those that remain.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from chladni_models.assembly.alignment import (
    Placement,
    best_placement,
    feasible_rotations,
    kabsch_fit,
    refine_placement,
)
from chladni_models.assembly.shapes import target_points
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.simulator import Simulator

__all__ = ["AcoShapeController", "AssemblyResult", "drop_strays", "rollout_assembly"]

logger = logging.getLogger(__name__)

#: Relative margin by which a predicted cost must undercut the current one to count as lowering it: the fields'
#: rounding would otherwise make a note that does nothing look like a (tiny) improvement.
_IMPROVEMENT_RTOL = 1e-9
#: Absolute margin of the same, mm^2 (a nanometre-scale misfit): on a perfect fit the relative margin vanishes.
_IMPROVEMENT_ATOL_MM2 = 1e-12


def drop_strays(particles_mm: np.ndarray, placed_mm: np.ndarray, drop_factor: float = 6.0) -> np.ndarray:
    """Which particles are strays: farther from their placed target than ``drop_factor`` times the mean distance.

    Parameters
    ----------
    particles_mm, placed_mm : array (n, 2)
        Particle positions and each particle's placed target, mm.
    drop_factor : float
        The multiple of the mean distance beyond which a particle leaves the shape (the paper: 5 to 7).

    Returns
    -------
    bool array (n,)
        True for a stray.
    """
    p, t = np.asarray(particles_mm, dtype=float), np.asarray(placed_mm, dtype=float)
    if p.shape != t.shape or p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"particles_mm and placed_mm must both be (n, 2), got {p.shape} and {t.shape}")
    if not drop_factor > 0:
        raise ValueError(f"drop_factor must be positive, got {drop_factor}")
    distance = np.hypot(*(p - t).T)
    return distance > drop_factor * distance.mean()


class ShapeMembership:
    """Which particles are in the shape (:attr:`dropped`), as every assembly controller keeps it."""

    dropped: np.ndarray | None = None

    def exclude(self, mask: np.ndarray) -> None:
        """Take the particles where ``mask`` (P,) holds out of the shape (e.g. those that left the plate)."""
        mask = np.asarray(mask, dtype=bool)
        self.dropped = mask.copy() if self.dropped is None else self.dropped | mask

    def _positions(self, xy_mm: np.ndarray) -> np.ndarray:
        """``xy_mm`` (P, 2) as floats; a particle without a finite position leaves the shape."""
        xy = np.asarray(xy_mm, dtype=float)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"xy_mm must be (P, 2), got {xy.shape}")
        if self.dropped is None or self.dropped.shape != (xy.shape[0],):
            self.dropped = np.zeros(xy.shape[0], dtype=bool)
        self.dropped |= ~np.isfinite(xy).all(1)
        return xy


class AcoShapeController(ShapeMembership):
    """Plays the note that best assembles the particles into a shape, after the published method.

    Parameters
    ----------
    model : PlateModel, path or Simulator
        The plate model; only its mean field is used (a Simulator is used as is, through ``expected_positions``).
    targets_mm : array (m, 2)
        Target points of the shape, mm (e.g. :func:`.shapes.target_points`), at least as many as particles.
    shape : optional
        The shape the targets came from (anything :func:`.shapes.target_points` takes) and ``size_mm`` its size:
        when given, dropping particles re-places the targets for those that remain at the same density (the size
        shrinks by the square root of the particle fraction); without it the remaining particles keep the targets.
    size_mm : float, optional
        See ``shape``.
    n_rotations : int
        Starting rotations of the placement search (16: every 22.5 degrees).
    keep_within : float
        Keep the placements within this fraction of the best cost (0.05: 5 %).
    drop_factor : float
        Drop particles farther than this many mean distances from their targets (the paper: 5 to 7); ``inf``
        never drops.
    seed : int
        Seed of the target re-placement.

    Attributes
    ----------
    dropped : bool array (P,) or None
        Particles no longer in the shape (set on the first :meth:`act`, or by :meth:`exclude`).
    last_cost_mm2 : float
        Cost of the best placement at the last :meth:`act`, mm^2.
    last_placements : list of Placement
        The kept placements at the last :meth:`act` (indices among the particles still in the shape).
    """

    def __init__(self, *, model: PlateModel | str | os.PathLike[str] | Simulator, targets_mm: Any,
                 shape: Any = None, size_mm: float | None = None, n_rotations: int = 16, keep_within: float = 0.05,
                 drop_factor: float = 6.0, seed: int = 0) -> None:
        self.simulator = model if isinstance(model, Simulator) else Simulator(model, noise="none", dtype=np.float64)
        self.n_notes = self.simulator.n_notes
        self.targets_mm = np.asarray(targets_mm, dtype=float).reshape(-1, 2)
        self.shape = shape
        self.size_mm = size_mm
        if shape is not None and size_mm is None:
            raise ValueError("shape needs size_mm, the size its targets were placed at")
        self.n_rotations = int(n_rotations)
        self.keep_within = float(keep_within)
        self.drop_factor = float(drop_factor)
        self.seed = int(seed)
        self.dropped: np.ndarray | None = None
        self.last_cost_mm2 = float("nan")
        self.last_placements: list[Placement] = []
        self._initial_targets = self.targets_mm.shape[0]

    def _replace_targets(self, n_kept: int) -> None:
        if self.shape is None:
            return
        size = self.size_mm * np.sqrt(n_kept / self._initial_targets)  # the same particles per area
        self.targets_mm = target_points(self.shape, n_kept, size, np.random.default_rng(self.seed))
        logger.info("re-placed %d targets at %.3g mm after dropping strays", n_kept, size)

    def place(self, xy_mm: np.ndarray) -> list[Placement]:
        """The kept placements for the particles still in the shape, after dropping strays (updates :attr:`dropped`).

        Parameters
        ----------
        xy_mm : array (P, 2)
            Positions of every particle, mm (non-finite ones are dropped).
        """
        xy = self._positions(xy_mm)
        kept = feasible_rotations(xy[~self.dropped], self.targets_mm, self.n_rotations, self.keep_within)
        strays = drop_strays(xy[~self.dropped], kept[0].placed_mm, self.drop_factor)
        if strays.any():
            self.dropped[np.flatnonzero(~self.dropped)[strays]] = True
            logger.info("dropped %d stray particle(s) from the shape", int(strays.sum()))
            self._replace_targets(int((~self.dropped).sum()))
            kept = feasible_rotations(xy[~self.dropped], self.targets_mm, self.n_rotations, self.keep_within)
        self.last_placements = kept
        self.last_cost_mm2 = kept[0].cost_mm2
        return kept

    def predicted_costs(self, xy_mm: np.ndarray, placements: list[Placement]) -> np.ndarray:
        """Predicted cost of every kept placement after every note, array (len(placements), n_notes) in mm^2.

        Each placement's assigned targets are Kabsch-aligned to the mean-field positions after the note (the
        assignment is kept); a note that takes a particle off the plate costs ``inf``.
        """
        xy = np.asarray(xy_mm, dtype=float)[~self.dropped]
        k = self.n_notes
        predicted, off = self.simulator.expected_positions(np.broadcast_to(xy, (k, *xy.shape)), np.arange(k))
        predicted = np.asarray(predicted, dtype=float)
        sources = np.stack([self.targets_mm[pl.assignment] for pl in placements])  # (J, n, 2)
        _, cost, _ = kabsch_fit(np.broadcast_to(sources[:, None], (len(placements), k, *xy.shape)),
                               np.broadcast_to(predicted[None], (len(placements), k, *xy.shape)))
        bad = off.any(-1) | ~np.isfinite(predicted).all((-1, -2))
        return np.where(bad[None, :] | ~np.isfinite(cost), np.inf, cost)

    def act(self, xy_mm: np.ndarray, rng: np.random.Generator) -> int:
        """The note to play for particles at ``xy_mm`` (P, 2) mm: the lowest predicted cost, or a random one
        (drawn from ``rng``) when no note lowers the current cost."""
        placements = self.place(xy_mm)
        cost = self.predicted_costs(xy_mm, placements)
        best = float(cost.min())
        if best < self.last_cost_mm2 * (1.0 - _IMPROVEMENT_RTOL) - _IMPROVEMENT_ATOL_MM2:
            return int(np.unravel_index(np.argmin(cost), cost.shape)[1])
        return int(rng.integers(self.n_notes))


@dataclass
class AssemblyResult:
    """Outcome of :func:`rollout_assembly` over T plays of P particles.

    Attributes
    ----------
    positions_mm : array (T + 1, P, 2)
        Positions before each play (row 0: the start) and after the last, mm.
    notes : int array (T,)
        Note of each play.
    cost_mm2 : array (T + 1,)
        The aligned cost of the particles in the shape before each play and after the last, mm^2: the lower of
        the controller's own placement and the last play's measured assignment refined (ICP), so every
        controller is measured alike; after the last play the 16-rotation search is added.
    in_shape_mask : bool array (T + 1, P)
        Which particles are in the shape at each of those times (a stray dropped before a play is out of it).
    lost_mask : bool array (T + 1, P)
        Which particles have left the plate by each of those times.
    placed_mm : array (T + 1, P, 2)
        Each particle's target in the placement of ``cost_mm2``, mm (NaN for a particle out of the shape).
    dropped : bool array (P,)
        Particles dropped from the shape by the end (strays, and those that left the plate).
    off_plate : bool array (P,)
        Particles that left the plate.
    plan_ms : array (T,)
        Wall time the controller took to choose each play's note, ms.
    plan_cpu_ms : array (T,)
        CPU time of the calling thread for the same, ms: on a shared machine, the time on one core.
    """

    positions_mm: np.ndarray
    notes: np.ndarray
    cost_mm2: np.ndarray
    in_shape_mask: np.ndarray
    lost_mask: np.ndarray
    placed_mm: np.ndarray
    dropped: np.ndarray
    off_plate: np.ndarray
    plan_ms: np.ndarray
    plan_cpu_ms: np.ndarray

    @property
    def in_shape(self) -> np.ndarray:
        """Particles in the shape at each time, int array (T + 1,)."""
        return self.in_shape_mask.sum(1)

    @property
    def rms_mm(self) -> np.ndarray:
        """RMS distance of the particles in the shape to their aligned targets at each time, array (T + 1,) mm."""
        return np.sqrt(self.cost_mm2 / np.maximum(self.in_shape, 1))

    def plays_to(self, rms_mm: float) -> int | None:
        """Plays until the RMS first falls to ``rms_mm`` or below (0: at the start; None: never)."""
        below = np.flatnonzero(self.rms_mm <= rms_mm)
        return int(below[0]) if below.size else None


def _controller_placement(controller: Any) -> Placement | None:
    placement = getattr(controller, "last_placement", None)
    if placement is None and getattr(controller, "last_placements", None):
        placement = controller.last_placements[0]
    return placement


def rollout_assembly(plate: Any, controller: Any, start_xy: Any, max_plays: int, rng: np.random.Generator,
                     progress: Any = None, *, gone_after: int = 1) -> AssemblyResult:
    """Run ``controller`` for ``max_plays`` plays on one plate, simulated or real.

    Parameters
    ----------
    plate : chladni_models.simulation.env.Rig
        The plate seam, already reset to ``start_xy``: ``play(note) -> (xy (P, 2), off (P,))``. A simulated plate
        is a :class:`~chladni_models.simulation.env.SimulatedRig` (its simulator's stream draws the noise), a
        real or virtual one a camera rig (:mod:`chladni_models.rig`).
    controller : AcoShapeController or AssemblyPlanner
        Picks the notes (``act``, ``place``, ``exclude``, ``targets_mm``, ``dropped``); it keeps its state, so
        use a fresh one per rollout.
    start_xy : array (P, 2)
        Start positions, mm.
    max_plays : int
        Number of plays.
    rng : numpy Generator
        Randomness of the controller (its random notes).
    progress : callable, optional
        Called with no argument after each play (e.g. a progress bar's ``update``).
    gone_after : int
        A particle the plate reports off (off the plate, or not seen by a rig's tracker) after this many plays
        in a row leaves the shape for good and keeps its last position (1 for a simulated plate, whose
        off-plate flag is for good; :data:`~chladni_models.core.task.RIG_LOST_PLAYS` on a rig).
    """
    import time

    xy = np.array(start_xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"start_xy must be (P, 2), got {xy.shape}")
    t_max = int(max_plays)
    positions = np.empty((t_max + 1, *xy.shape))
    positions[0] = xy
    notes = np.empty(t_max, dtype=np.int64)
    costs = np.empty(t_max + 1)
    in_shape = np.zeros((t_max + 1, xy.shape[0]), dtype=bool)
    lost = np.zeros((t_max + 1, xy.shape[0]), dtype=bool)
    placed = np.full((t_max + 1, *xy.shape), np.nan)
    plan_ms = np.empty(t_max)
    plan_cpu_ms = np.empty(t_max)
    off_plate = np.zeros(xy.shape[0], dtype=bool)
    missing = np.zeros(xy.shape[0], dtype=np.int64)  # plays in a row each particle has been reported off
    measured: tuple[np.ndarray, np.ndarray, int] | None = None  # (kept mask, assignment, number of targets)

    def measure(t: int, final: bool = False) -> None:
        nonlocal measured
        kept = ~controller.dropped
        targets = controller.targets_mm
        own = _controller_placement(controller)
        candidates = [own] if own is not None else []
        if measured is not None and measured[2] == targets.shape[0] and measured[0].shape == kept.shape \
                and not (kept & ~measured[0]).any():
            candidates.append(refine_placement(xy[kept], targets, measured[1][kept[measured[0]]], 2))
        if final or not candidates:
            candidates.append(best_placement(xy[kept], targets, None))
        best = min(candidates, key=lambda pl: pl.cost_mm2)
        measured = (kept.copy(), best.assignment, targets.shape[0])
        costs[t], in_shape[t], lost[t] = best.cost_mm2, kept, off_plate
        placed[t][kept] = best.placed_mm

    for t in range(t_max):
        t0, c0 = time.perf_counter(), time.thread_time()
        notes[t] = controller.act(xy, rng)
        plan_ms[t], plan_cpu_ms[t] = 1e3 * (time.perf_counter() - t0), 1e3 * (time.thread_time() - c0)
        measure(t)
        new, off = plate.play(int(notes[t]))
        missing = np.where(np.asarray(off, bool).reshape(-1), missing + 1, 0)
        off_plate |= missing >= gone_after
        # A particle gone is gone for good: it keeps its last position on the plate and leaves the shape.
        xy = np.where(off_plate[:, None], xy, np.asarray(new, dtype=float).reshape(-1, 2))
        controller.exclude(off_plate)
        positions[t + 1] = xy
        if progress is not None:
            progress()
    controller.place(xy)
    measure(t_max, final=True)
    return AssemblyResult(positions, notes, costs, in_shape, lost, placed, controller.dropped.copy(), off_plate,
                          plan_ms, plan_cpu_ms)
