"""The project's assembly planner: a lookahead over notes on the mean field, beside the published method.

:class:`AssemblyPlanner` (``--controller planner``) keeps what the published controller (:mod:`.baseline`) does
right, the note chosen by the aligned cost predicted with the mean field, and changes five things, each
measured against it in ``benchmarks/assembly.py`` (``docs/assembly.md``):

1. **Lookahead.** A beam search over sequences of ``depth`` notes (``beam`` best partial sequences kept per
   level), plus every note repeated up to ``max(repeats)`` times: a note that helps only after a few plays (a
   slow drift of the whole cluster) or only after another note is found, where a one-play look sees none. A
   sequence scores the lowest predicted cost along it; the best one is played out (``commit``), re-checked before
   each play, so that a gain the horizon keeps ahead is not chased for ever.
2. **The noise field as a penalty.** Each predicted play adds the variance the model's noise field gives its
   particles (``noise_weight`` times the sum of ``std_x^2 + std_y^2``, mm^2): the expected cost, not the cost of
   the mean, so noisy regions cost what they cost on the plate.
3. **Re-assignment only when it pays.** The assignment of the last play is refined (ICP: re-assign to the
   placed targets, re-fit, kept only when cheaper) instead of redrawn from 16 rotations every play; the
   16-rotation search runs every ``search_every`` plays and is taken only when cheaper. The lookahead keeps the
   assignment fixed, as the published method does within a play.
4. **No drops, and away from the edges.** A particle far from its target stays in the shape and in the cost, so
   the lookahead works on bringing it back instead of shrinking the shape around the others; only particles that
   left the plate leave the shape. Predicted positions within ``edge_margin_mm`` of the plate's edge are
   penalised, since there the noise alone can throw a particle off.
5. **An escape on the model, then a hold.** When no sequence lowers the cost, random openings followed by
   one-play-best plays are tried on the mean field and the best one that does is followed; when none does
   either, the note of least predicted harm is played (``hold``) instead of a random note on the plate.

All predictions for all notes of a level are one batched call of the simulator's mean field (numpy); the cost of
every predicted configuration is the closed-form 2-D Kabsch optimum (:func:`.alignment.kabsch_cost`).

:func:`controllability` is the diagnostic of what any controller can still do at a configuration, to first order:
the effective rank of the notes' displacements in the shape space (rigid motions removed) and the fraction of the
aligned squared error that a non-negative combination of plays can remove. A rank far below the ``2 P - 3`` shape
dimensions, or a small correctable fraction where the cost has stopped falling, says that a deeper search gains
little there (what it finds on the lab's plates: ``docs/assembly.md``, "What the benchmark says").
:func:`quiet_placement` is the placement of the shape that a mix of notes deforms least per play.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import nnls

from chladni_models.assembly.alignment import Placement, best_placement, kabsch_cost, refine_placement
from chladni_models.assembly.baseline import ShapeMembership
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.simulator import Simulator

__all__ = ["AssemblyPlanner", "Controllability", "controllability", "quiet_placement"]

logger = logging.getLogger(__name__)

#: Relative margin by which a plan must undercut the current cost to be played (the baseline's rule).
_IMPROVEMENT_RTOL = 1e-9


class AssemblyPlanner(ShapeMembership):
    """Plays the first note of the best short sequence of notes for assembling the particles into a shape.

    Parameters
    ----------
    model : PlateModel, path or Simulator
        The plate model: its mean field predicts the plays, its noise field is the penalty (a Simulator is used
        as is, through ``expected_positions`` and ``noise_std``).
    targets_mm : array (m, 2)
        Target points of the shape, mm, at least as many as particles.
    depth : int
        Plays of the beam search (>= 1; 1 is the one-play look of the published method).
    beam : int
        Partial sequences kept per level of the search (>= 1).
    repeats : sequence of int
        Repetitions of one note that are scored as well (e.g. ``(1, 2, 4, 8, 16)``; empty: none).
    noise_weight : float
        Weight of the predicted noise variance in the score (0: the mean field only).
    search_every : int
        Plays between 16-rotation placement searches (>= 1); in between the last assignment is refined.
    n_rotations : int
        Starting rotations of that search.
    escape_samples, escape_random, escape_greedy : int
        When no sequence lowers the cost: ``escape_samples`` random openings of ``escape_random`` notes, each
        followed by ``escape_greedy`` plays of the one-play best note, are tried on the mean field, and the best
        that undercuts the current cost is followed (:meth:`escape`); 0 samples: a random note, as published.
    commit : bool
        Play the chosen sequence out, re-checking before each play that what is left of it still promises to
        undercut the current cost (False: re-plan from scratch every play).
    hold : bool
        When neither the search nor the escape lowers the cost, play the note of the lowest predicted score (the
        least harm) instead of a random one (False: a random note, as published).
    edge_margin_mm, edge_weight : float
        Predicted particles closer to the plate's edge than the margin add ``edge_weight`` (mm^2 per mm^2)
        times the squared depth inside it to the score: the noise alone throws a particle there off the plate.

    Attributes
    ----------
    dropped : bool array (P,) or None
        Particles out of the shape: only those that left the plate (:meth:`exclude`) or have no position.
    last_cost_mm2 : float
        Cost of the placement at the last :meth:`place`, mm^2.
    last_placement : Placement or None
        That placement (indices among the particles still in the shape).
    """

    def __init__(self, *, model: PlateModel | str | os.PathLike[str] | Simulator, targets_mm: Any, depth: int = 4,
                 beam: int = 16, repeats: tuple[int, ...] = (1, 2, 4, 8, 16), noise_weight: float = 1.0,
                 search_every: int = 25, n_rotations: int = 16, escape_samples: int = 32,
                 escape_random: int = 4, escape_greedy: int = 6,
                 edge_margin_mm: float = 2.0, edge_weight: float = 100.0, commit: bool = True,
                 hold: bool = True) -> None:
        self.simulator = model if isinstance(model, Simulator) else Simulator(model, noise="none", dtype=np.float64)
        self.n_notes = self.simulator.n_notes
        self.targets_mm = np.asarray(targets_mm, dtype=float).reshape(-1, 2)
        if int(depth) < 1 or int(beam) < 1 or int(search_every) < 1:
            raise ValueError(f"depth, beam and search_every must be at least 1, got {depth}, {beam}, {search_every}")
        if any(int(r) < 1 for r in repeats):
            raise ValueError(f"repeats must be positive numbers of plays, got {tuple(repeats)}")
        if not (np.isfinite(noise_weight) and noise_weight >= 0):
            raise ValueError(f"noise_weight must be a non-negative number, got {noise_weight}")
        self.depth, self.beam = int(depth), int(beam)
        self.repeats = tuple(sorted({int(r) for r in repeats}))
        self.noise_weight = float(noise_weight)
        self.search_every, self.n_rotations = int(search_every), int(n_rotations)
        self.escape_samples, self.escape_random = int(escape_samples), int(escape_random)
        self.escape_greedy = int(escape_greedy)
        self._plan: list[int] = []
        self.edge_margin_mm, self.edge_weight = float(edge_margin_mm), float(edge_weight)
        self.commit, self.hold = bool(commit), bool(hold)
        self.best_path: list[int] = []
        self._current = float("nan")
        self.dropped: np.ndarray | None = None
        self.last_cost_mm2 = float("nan")
        self.last_placement: Placement | None = None
        self._plays = 0
        self._kept: np.ndarray | None = None  # which particles the last placement's assignment is of

    # ------------------------------------------------------------------ placement
    def place(self, xy_mm: np.ndarray) -> Placement:
        """The placement of the targets on the particles still in the shape (updates :attr:`last_placement`).

        The last assignment refined, or every ``search_every`` plays (and at the first) the 16-rotation search
        too, whichever is cheaper.

        Parameters
        ----------
        xy_mm : array (P, 2)
            Positions of every particle, mm (non-finite ones leave the shape).
        """
        xy = self._positions(xy_mm)
        kept = ~self.dropped
        previous = None
        if self.last_placement is not None and self._kept is not None and self._kept.shape == kept.shape:
            # The assignment of the particles still in the shape (one that left frees its target).
            previous = self.last_placement.assignment[kept[self._kept]]
        search = previous is None or self._plays % self.search_every == 0
        if search:
            placement = best_placement(xy[kept], self.targets_mm, previous, self.n_rotations)
        else:
            placement = refine_placement(xy[kept], self.targets_mm, previous)
        self.last_placement, self._kept = placement, kept.copy()
        self.last_cost_mm2 = placement.cost_mm2
        return placement

    # ------------------------------------------------------------------ the search
    def scores(self, xy_mm: np.ndarray, placement: Placement) -> np.ndarray:
        """The best predicted score reachable by a sequence starting with each note, array (n_notes,) in mm^2.

        A sequence scores its lowest predicted cost (Kabsch cost of the assigned targets to the mean-field
        positions, plus ``noise_weight`` times the noise variance accumulated along it); one that takes a
        particle off the plate scores ``inf`` from there on.
        """
        xy = np.asarray(xy_mm, dtype=float)[~self.dropped]
        source = self.targets_mm[placement.assignment]
        k = self.n_notes
        notes = np.arange(k)
        best = np.full(k, np.inf)
        # The noise variance each note adds, taken where the particles are now: the noise field varies over
        # millimetres, a few plays move the particles a fraction of that, and one evaluation instead of one per
        # level saves much of the search's time (docs/assembly.md, the planner's point 2).
        added = np.zeros(k)
        if self.noise_weight > 0:
            std = np.asarray(self.simulator.noise_std(np.broadcast_to(xy, (k, *xy.shape)), notes), dtype=float)
            added = np.nansum(std * std, axis=(-1, -2))
        states, variance, first = xy[None], np.zeros(1), np.full(1, -1)
        paths = np.empty((1, 0), dtype=np.int64)  # the notes leading to each beam state
        self.best_path, lowest = [], np.inf
        for level in range(self.depth):
            b = states.shape[0]
            batch = np.broadcast_to(states[:, None], (b, k, *xy.shape))
            predicted, off = self.simulator.expected_positions(batch, notes)
            predicted = np.asarray(predicted, dtype=float)
            var = variance[:, None] + added[None, :]
            score = kabsch_cost(source, predicted) + self.noise_weight * var + self._edge(predicted)
            score[off.any(-1) | ~np.isfinite(score)] = np.inf
            starts = np.broadcast_to(notes if level == 0 else first[:, None], (b, k)).ravel()
            scaled = score.ravel()
            np.minimum.at(best, starts, scaled)
            children = np.column_stack([np.repeat(paths, k, axis=0), np.tile(notes, b)])
            top = int(np.argmin(scaled))
            if scaled[top] < lowest:
                lowest, self.best_path = float(scaled[top]), children[top].tolist()
            order = np.argsort(score.ravel(), kind="stable")[: self.beam]
            order = order[np.isfinite(score.ravel()[order])]
            if order.size == 0:
                break
            states = predicted.reshape(-1, *xy.shape)[order]
            variance, first, paths = var.ravel()[order], starts[order], children[order]
        longer = [r for r in self.repeats if r > self.depth]
        if longer:
            # Each note repeated: the beam's levels already cover the repetitions up to its depth.
            states = np.broadcast_to(xy, (k, *xy.shape)).copy()
            alive = np.ones(k, dtype=bool)
            for r in range(1, longer[-1] + 1):
                predicted, off = self.simulator.expected_positions(states, notes)
                states = np.asarray(predicted, dtype=float)
                alive &= ~off.any(-1) & np.isfinite(states).all((-1, -2))
                if r in longer:
                    safe = np.where(alive[:, None, None], states, 0.0)
                    score = np.where(alive, kabsch_cost(source, safe) + self.noise_weight * r * added
                                     + self._edge(safe), np.inf)
                    scaled = score
                    np.minimum(best, scaled, out=best)
                    top = int(np.argmin(scaled))
                    if scaled[top] < lowest:
                        lowest, self.best_path = float(scaled[top]), [top] * r
        return best

    def _edge(self, xy: np.ndarray) -> np.ndarray:
        """The position penalty of configurations (..., n, 2), mm^2: ``edge_weight`` times the squared depth inside
        the edge margin."""
        if self.edge_margin_mm <= 0 or self.edge_weight == 0:
            return np.zeros(xy.shape[:-2])
        w, h = self.simulator.plate_size_mm
        gap = np.minimum(np.minimum(xy[..., 0], w - xy[..., 0]), np.minimum(xy[..., 1], h - xy[..., 1]))
        depth = np.clip(self.edge_margin_mm - gap, 0.0, None)
        return self.edge_weight * np.sum(depth * depth, axis=-1)

    def _path_cost(self, xy: np.ndarray, source: np.ndarray, notes: list[int]) -> float:
        """Lowest predicted cost along a sequence of notes from ``xy`` (inf once a particle leaves the plate)."""
        best = np.inf
        for note in notes:
            predicted, off = self.simulator.expected_positions(xy, note)
            if off.any():
                break
            xy = np.asarray(predicted, dtype=float)
            best = min(best, float(kabsch_cost(source, xy) + self._edge(xy)))
        return best

    def escape(self, xy_mm: np.ndarray, placement: Placement, rng: np.random.Generator) -> list[int]:
        """A sequence of notes out of a local minimum, found on the mean field: ``escape_samples`` random
        sequences of ``escape_random`` notes, each followed by ``escape_greedy`` plays of the one-play best note;
        the one reaching the lowest cost, cut where it reaches it (empty when none undercuts the current cost)."""
        if self.escape_samples < 1 or self.escape_random + self.escape_greedy < 1:
            return []
        xy = np.asarray(xy_mm, dtype=float)[~self.dropped]
        source = self.targets_mm[placement.assignment]
        s, k = self.escape_samples, self.n_notes
        length = self.escape_random + self.escape_greedy
        sequences = np.empty((s, length), dtype=np.int64)
        sequences[:, : self.escape_random] = rng.integers(k, size=(s, self.escape_random))
        states = np.broadcast_to(xy, (s, *xy.shape)).copy()
        alive = np.ones(s, dtype=bool)
        path = np.full((s, length), np.inf)
        for step in range(length):
            if step < self.escape_random:
                predicted, off = self.simulator.expected_positions(states, sequences[:, step])
                safe = np.nan_to_num(np.asarray(predicted, dtype=float))
                cost = kabsch_cost(source, safe) + self._edge(safe)
                off = off.any(-1)
            else:
                batch = np.broadcast_to(states[:, None], (s, k, *xy.shape))
                every, off_all = self.simulator.expected_positions(batch, np.arange(k))
                every = np.asarray(every, dtype=float)
                safe = np.nan_to_num(every)
                cost_all = kabsch_cost(source, safe) + self._edge(safe)
                cost_all[off_all.any(-1)] = np.inf
                choice = np.argmin(cost_all, axis=1)
                sequences[:, step] = choice
                predicted, cost = every[np.arange(s), choice], cost_all[np.arange(s), choice]
                off = ~np.isfinite(cost)
            alive &= ~off
            states = np.where(alive[:, None, None], np.asarray(predicted, dtype=float), states)
            path[:, step] = np.where(alive, cost, np.inf)
        flat = int(np.argmin(path))
        i, j = divmod(flat, length)
        if not path[i, j] < self._current * (1.0 - _IMPROVEMENT_RTOL):
            return []
        return [int(n) for n in sequences[i, : j + 1]]

    def act(self, xy_mm: np.ndarray, rng: np.random.Generator) -> int:
        """The note to play for particles at ``xy_mm`` (P, 2) mm: the first of the best sequence, or a random
        one (drawn from ``rng``) when no sequence is predicted to lower the current cost."""
        placement = self.place(xy_mm)
        self._current = self.last_cost_mm2 + float(self._edge(np.asarray(xy_mm, dtype=float)[~self.dropped]))
        self._plays += 1
        if self._plan:
            # An escape is followed while what is left of it still promises to undercut the current cost.
            rest = self._path_cost(np.asarray(xy_mm, dtype=float)[~self.dropped],
                                   self.targets_mm[placement.assignment], self._plan)
            if rest < self._current * (1.0 - _IMPROVEMENT_RTOL):
                return self._plan.pop(0)
            self._plan = []
        best = self.scores(xy_mm, placement)
        note = int(np.argmin(best))
        if best[note] < self._current * (1.0 - _IMPROVEMENT_RTOL):
            if self.commit and self.best_path and self.best_path[0] == note:
                # The chosen sequence is played out (re-checked every play): re-planning alone would chase a
                # gain that a receding horizon keeps ahead, a note repeated towards a dip that never comes.
                self._plan = self.best_path[1:]
            return note
        self._plan = self.escape(xy_mm, placement, rng)
        if self._plan:
            return self._plan.pop(0)
        if self.hold and np.isfinite(best[note]):
            # Nothing found lowers the cost: the note that raises it least holds the shape against the noise,
            # where a random note (the published fallback) can undo the gains of many plays at once.
            return note
        return int(rng.integers(self.n_notes))



@dataclass
class Controllability:
    """What the notes can do at one configuration, to first order (:func:`controllability`).

    Attributes
    ----------
    effective_rank : int
        Singular values of the notes' shape-space displacements above ``rank_rtol`` times the largest.
    shape_dimensions : int
        Dimensions of the shape space, ``2 P - 3`` (positions modulo a rotation and a translation).
    correctable_fraction : float
        Fraction of the squared aligned error (shape-space part) that the best non-negative combination of one
        play's displacements removes, in [0, 1] (1 when there is no error).
    plays : float
        Total plays of that combination (the sum of its weights): how far the linearisation is stretched.
    """

    effective_rank: int
    shape_dimensions: int
    correctable_fraction: float
    plays: float


def _shape_part(vectors: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``vectors`` (..., P, 2) with their translation and their rotation about the mean of ``xy`` (P, 2) removed."""
    centred = xy - xy.mean(0)
    out = vectors - vectors.mean(-2, keepdims=True)
    spin = np.column_stack([-centred[:, 1], centred[:, 0]])  # orthogonal to both translations
    norm = float(np.sum(spin * spin))
    if norm > 0:
        out = out - np.einsum("...pi,pi->...", out, spin)[..., None, None] * spin / norm
    return out


def controllability(simulator: Any, xy_mm: Any, placed_mm: Any, rank_rtol: float = 0.05) -> Controllability:
    """How much of the aligned error at ``xy_mm`` any sequence of plays could remove, to first order.

    Each note moves the particles by its mean-field displacement ``d_k`` (P, 2); a sequence of plays that stays
    within the fields' linear range moves them by ``sum_k w_k d_k`` with ``w_k >= 0`` plays of note ``k``. Modulo
    the rotation and translation the alignment is free to choose, that sum spans at most the notes' effective
    rank of the ``2 P - 3`` shape dimensions, and the error ``xy - placed`` is correctable only as far as the
    non-negative combinations reach it (NNLS). A small fraction at a configuration where the cost has stopped
    falling says that no controller, however deep its search, gains more there without leaving the linear range.

    Parameters
    ----------
    simulator : Simulator
        Anything with ``n_notes`` and ``expected_positions(xy (K, P, 2), notes (K,)) -> (xy, off (K, P))``.
    xy_mm : array (P, 2)
        Particle positions, mm (P >= 2).
    placed_mm : array (P, 2)
        Each particle's aligned target, mm (e.g. ``best_placement(...).placed_mm``).
    rank_rtol : float
        Relative threshold of the effective rank (0.05: singular values above 5 % of the largest).

    Returns
    -------
    Controllability
        Notes that take a particle off the plate (or into a cell without data) are left out.
    """
    xy = np.asarray(xy_mm, dtype=float)
    placed = np.asarray(placed_mm, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2 or placed.shape != xy.shape:
        raise ValueError(f"xy_mm and placed_mm must both be (P, 2) with P >= 2, got {xy.shape} and {placed.shape}")
    if not (np.isfinite(xy).all() and np.isfinite(placed).all()):
        raise ValueError("xy_mm and placed_mm must be finite")
    if not 0 < rank_rtol < 1:
        raise ValueError(f"rank_rtol must be in (0, 1), got {rank_rtol}")
    k = int(simulator.n_notes)
    predicted, off = simulator.expected_positions(np.broadcast_to(xy, (k, *xy.shape)), np.arange(k))
    moves = np.asarray(predicted, dtype=float) - xy
    usable = ~np.asarray(off).any(-1) & np.isfinite(moves).all((-1, -2))
    dims = 2 * xy.shape[0] - 3
    error = _shape_part((xy - placed)[None], xy)[0].ravel()
    if not usable.any():
        return Controllability(0, dims, 0.0 if error @ error > 0 else 1.0, 0.0)
    a = _shape_part(moves[usable], xy).reshape(int(usable.sum()), -1).T  # (2 P, notes)
    singular = np.linalg.svd(a, compute_uv=False)
    rank = int(np.sum(singular > rank_rtol * singular[0])) if singular[0] > 0 else 0
    total = float(error @ error)
    if total == 0:
        return Controllability(rank, dims, 1.0, 0.0)
    weights, residual = nnls(a, -error)
    return Controllability(rank, dims, float(np.clip(1.0 - residual**2 / total, 0.0, 1.0)), float(weights.sum()))


def quiet_placement(simulator: Any, targets_mm: Any, margin_mm: float = 3.0, n_translations: int = 7,
                    n_rotations: int = 8) -> tuple[np.ndarray, float]:
    """The placement of the shape that the notes, mixed at the best frequencies, deform least per play.

    Each candidate (``n_translations`` x ``n_translations`` centres keeping ``margin_mm`` from the plate's edge,
    times ``n_rotations`` rotations) puts the targets on the plate; its drift is the smallest shape-space RMS
    displacement per play of any mix of the notes (weights on the simplex, first order: the shape held by
    alternating notes in those proportions deforms at that rate). The lowest drift wins.

    Parameters
    ----------
    simulator : Simulator
        Anything with ``n_notes``, ``plate_size_mm`` and ``expected_positions`` (see :func:`controllability`).
    targets_mm : array (m, 2)
        Target points of the shape, mm (any position: they are centred first).
    margin_mm : float
        Smallest distance of a placed target from the plate's edge, mm.
    n_translations, n_rotations : int
        Candidate centres per axis and rotations (every ``360 / n_rotations`` degrees).

    Returns
    -------
    placed : array (m, 2)
        The targets at the quietest placement, mm.
    drift_mm : float
        Its drift, mm RMS per play (inf when every candidate takes a target off the plate).
    """
    from chladni_models.assembly.alignment import rotation_matrix

    targets = np.asarray(targets_mm, dtype=float).reshape(-1, 2)
    if targets.shape[0] < 2 or not np.isfinite(targets).all():
        raise ValueError(f"targets_mm must be at least 2 finite points, got shape {targets.shape}")
    if int(n_translations) < 1 or int(n_rotations) < 1:
        raise ValueError(f"n_translations and n_rotations must be at least 1, got {n_translations}, {n_rotations}")
    targets = targets - targets.mean(0)
    w, h = (float(v) for v in simulator.plate_size_mm)
    k = int(simulator.n_notes)
    best: tuple[float, np.ndarray] = (np.inf, targets + np.array([w / 2, h / 2]))
    for angle in 2.0 * np.pi * np.arange(int(n_rotations)) / int(n_rotations):
        turned = targets @ rotation_matrix(angle).T
        low, high = margin_mm - turned.min(0), np.array([w, h]) - margin_mm - turned.max(0)
        if np.any(low > high):
            continue  # the shape does not fit at this rotation
        for cx in np.linspace(low[0], high[0], int(n_translations)):
            for cy in np.linspace(low[1], high[1], int(n_translations)):
                placed = turned + np.array([cx, cy])
                predicted, off = simulator.expected_positions(np.broadcast_to(placed, (k, *placed.shape)),
                                                              np.arange(k))
                moves = np.asarray(predicted, dtype=float) - placed
                usable = ~np.asarray(off).any(-1) & np.isfinite(moves).all((-1, -2))
                if not usable.any():
                    continue
                a = _shape_part(moves[usable], placed).reshape(int(usable.sum()), -1).T
                # The simplex as a heavily weighted row of ones: NNLS then keeps the weights summing to 1.
                heavy = 1e3 * max(float(np.abs(a).max()), 1e-12)
                weights, _ = nnls(np.vstack([a, np.full((1, a.shape[1]), heavy)]), np.r_[np.zeros(a.shape[0]), heavy])
                drift = float(np.linalg.norm(a @ weights) / np.sqrt(placed.shape[0]))
                if drift < best[0]:
                    best = (drift, placed)
    return best[1], best[0]
