"""Placing a shape's target points on the particles: assignment, Kabsch alignment and the rotation search.

The shape may sit anywhere on the plate at any rotation. A placement assigns the particles to targets by minimum
total squared distance (Hungarian, :func:`assign`), then moves the assigned targets onto the particles by the best
rotation and translation (:func:`kabsch`); its cost is the remaining sum of squared distances, mm^2. Because the
assignment depends on the targets' starting rotation, :func:`feasible_rotations` tries ``n_rotations`` of them
(16: every 22.5 degrees) and keeps those within ``tolerance`` of the best cost.

Coordinates are mm, x right, y down; a rotation by a positive angle turns +x towards +y (clockwise as the camera
sees it, counter-clockwise in the x-y axes).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

__all__ = ["Placement", "aligned_cost", "assign", "best_placement", "feasible_rotations", "kabsch", "kabsch_cost",
           "kabsch_fit", "refine_placement", "rotation_matrix"]

logger = logging.getLogger(__name__)


def rotation_matrix(angle_rad: float | np.ndarray) -> np.ndarray:
    """Rotation matrices ``[[cos, -sin], [sin, cos]]``, array (..., 2, 2), for angles of any shape (rad)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _points(name: str, value: np.ndarray) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name} must be an array (n, 2) of at least one point, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def assign(particles: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The target of each particle that minimises the total squared distance (the Hungarian method).

    Parameters
    ----------
    particles : array (n, 2)
        Particle positions, mm.
    targets : array (m, 2), m >= n
        Target points, mm; with ``m > n`` some targets stay free.

    Returns
    -------
    int array (n,)
        ``targets[result[i]]`` is particle ``i``'s target; no target is used twice.
    """
    p, t = _points("particles", particles), _points("targets", targets)
    if p.shape[0] > t.shape[0]:
        raise ValueError(f"{p.shape[0]} particles need at least as many targets, got {t.shape[0]}")
    rows, cols = linear_sum_assignment(cdist(p, t, "sqeuclidean"))
    out = np.empty(p.shape[0], dtype=np.intp)
    out[rows] = cols
    return out


def kabsch(source: np.ndarray, dest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The proper rotation and translation that best map ``source`` onto ``dest`` (least squares).

    In 2-D the Kabsch (SVD) solution has a closed form: the angle is ``atan2(sum cross, sum dot)`` of the
    centred point pairs, which is exact, never a reflection (det +1 by construction) and vectorises over stacks.

    Parameters
    ----------
    source, dest : array (..., n, 2)
        Corresponding points, mm (any equal leading batch shape).

    Returns
    -------
    rotation : array (..., 2, 2)
        ``R`` with ``det R = +1``.
    translation : array (..., 2)
        ``t`` such that ``source @ R.T + t`` is closest to ``dest``.
    """
    src, dst = np.asarray(source, dtype=float), np.asarray(dest, dtype=float)
    if src.shape != dst.shape or src.ndim < 2 or src.shape[-1] != 2 or src.shape[-2] < 1:
        raise ValueError(f"source and dest must have the same shape (..., n, 2), got {src.shape} and {dst.shape}")
    cs, cd = src.mean(-2), dst.mean(-2)
    a, b = src - cs[..., None, :], dst - cd[..., None, :]
    dot = np.sum(a * b, axis=(-1, -2))
    cross = np.sum(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], axis=-1)
    rotation = rotation_matrix(np.arctan2(cross, dot))  # atan2(0, 0) = 0: no turn for coincident points
    translation = cd - np.einsum("...ij,...j->...i", rotation, cs)
    return rotation, translation


def kabsch_fit(source: np.ndarray, dest: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``source`` Kabsch-aligned onto ``dest``.

    Parameters
    ----------
    source, dest : array (..., n, 2)
        Corresponding points, mm.

    Returns
    -------
    placed : array (..., n, 2)
        The aligned source points, mm.
    cost : array (...,)
        Sum of squared distances between ``placed`` and ``dest``, mm^2.
    rotation : array (..., 2, 2)
        The rotation of the alignment.
    """
    rotation, translation = kabsch(source, dest)
    placed = np.einsum("...ij,...nj->...ni", rotation, source) + translation[..., None, :]
    return placed, np.sum((placed - dest) ** 2, axis=(-1, -2)), rotation


@dataclass
class Placement:
    """The targets placed on the particles from one starting rotation.

    Attributes
    ----------
    rotation_rad : float
        The starting rotation of the targets (about their mean) before the assignment, rad.
    assignment : int array (n,)
        Index of each particle's target in the unrotated target array.
    angle_rad : float
        Rotation of the fitted placement (Kabsch) applied to the unrotated targets, rad.
    translation_mm : array (2,)
        Translation of the fitted placement, mm: ``placed = targets[assignment] @ R(angle).T + translation``.
    placed_mm : array (n, 2)
        Particle ``i``'s placed target, mm.
    cost_mm2 : float
        Sum of squared distances between the particles and their placed targets, mm^2.
    """

    rotation_rad: float
    assignment: np.ndarray
    angle_rad: float
    translation_mm: np.ndarray
    placed_mm: np.ndarray
    cost_mm2: float


def aligned_cost(particles: np.ndarray, targets: np.ndarray, rotation_rad: float) -> Placement:
    """Rotate the targets, assign the particles to them, Kabsch-align the assigned targets to the particles.

    Parameters
    ----------
    particles : array (n, 2)
        Particle positions, mm.
    targets : array (m, 2), m >= n
        Target points, mm, anywhere (only their shape matters).
    rotation_rad : float
        Starting rotation of the targets about their mean, rad.

    Returns
    -------
    Placement
        The assignment, the fitted placement and its cost.
    """
    p, t = _points("particles", particles), _points("targets", targets)
    # Start the targets on the particles' mean: with more targets than particles the assignment is not
    # translation-invariant, and the shape may be anywhere on the plate.
    start = (t - t.mean(0)) @ rotation_matrix(rotation_rad).T + p.mean(0)
    assignment = assign(p, start)
    placed, cost, rotation = kabsch_fit(t[assignment], p)
    return Placement(float(rotation_rad), assignment, float(np.arctan2(rotation[1, 0], rotation[0, 0])),
                     p.mean(0) - t[assignment].mean(0) @ rotation.T, placed, float(cost))


def feasible_rotations(particles: np.ndarray, targets: np.ndarray, n_rotations: int = 16,
                       tolerance: float = 0.05) -> list[Placement]:
    """The placements from ``n_rotations`` evenly spaced starting rotations whose cost is within ``tolerance``.

    Parameters
    ----------
    particles : array (n, 2)
        Particle positions, mm.
    targets : array (m, 2), m >= n
        Target points, mm.
    n_rotations : int
        Starting rotations ``2 pi k / n_rotations``, k = 0 .. n_rotations - 1 (16: every 22.5 degrees).
    tolerance : float
        Keep a placement when its cost is at most ``(1 + tolerance)`` times the best (inclusive; 0.05: 5 %).

    Returns
    -------
    list of Placement
        The kept placements, best first (ties in rotation order).
    """
    if int(n_rotations) < 1:
        raise ValueError(f"n_rotations must be at least 1, got {n_rotations}")
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be a non-negative fraction, got {tolerance}")
    angles = 2.0 * np.pi * np.arange(int(n_rotations)) / int(n_rotations)
    placements = [aligned_cost(particles, targets, a) for a in angles]
    costs = np.array([pl.cost_mm2 for pl in placements])
    best = costs.min()
    kept = [placements[i] for i in np.argsort(costs, kind="stable") if costs[i] <= best * (1.0 + tolerance)]
    logger.debug("kept %d of %d rotations (best cost %.4g mm^2)", len(kept), len(placements), best)
    return kept


def kabsch_cost(source: np.ndarray, dest: np.ndarray) -> np.ndarray:
    """The cost of :func:`kabsch_fit` without forming the placed points: fast over large stacks of ``dest``.

    With ``a`` the centred source and ``b`` the centred destination, the best proper rotation leaves
    ``|a|^2 + |b|^2 - 2 hypot(sum a.b, sum a x b)`` (the 2-D Kabsch optimum in closed form).

    Parameters
    ----------
    source : array (n, 2)
        One set of points, mm (e.g. the assigned targets).
    dest : array (..., n, 2)
        Any stack of corresponding point sets, mm (e.g. predicted positions after every note).

    Returns
    -------
    array (...,)
        Sum of squared distances after the best rotation and translation, mm^2 (NaN where ``dest`` is).
    """
    src, dst = np.asarray(source, dtype=float), np.asarray(dest, dtype=float)
    if src.ndim != 2 or src.shape[1] != 2 or dst.shape[-2:] != src.shape:
        raise ValueError(f"source must be (n, 2) and dest (..., n, 2) of the same n, got {src.shape} and {dst.shape}")
    a = src - src.mean(0)
    n = src.shape[0]
    mean = dst.mean(-2)
    sb = np.sum(dst * dst, axis=(-1, -2)) - n * np.sum(mean * mean, axis=-1)
    # a is centred, so the sums against dst equal those against the centred dst.
    flat = dst.reshape(*dst.shape[:-2], 2 * n)
    dot = flat @ a.reshape(-1)
    cross = flat @ np.column_stack([-a[:, 1], a[:, 0]]).reshape(-1)
    return np.maximum(np.sum(a * a) + sb - 2.0 * np.hypot(dot, cross), 0.0)


def _placement(particles: np.ndarray, targets: np.ndarray, assignment: np.ndarray,
               rotation_rad: float) -> Placement:
    placed, cost, rotation = kabsch_fit(targets[assignment], particles)
    return Placement(float(rotation_rad), assignment, float(np.arctan2(rotation[1, 0], rotation[0, 0])),
                     particles.mean(0) - targets[assignment].mean(0) @ rotation.T, placed, float(cost))


def refine_placement(particles: np.ndarray, targets: np.ndarray, assignment: np.ndarray,
                     max_iterations: int = 5) -> Placement:
    """Improve a placement by alternating assignment and alignment (ICP) until the cost stops falling.

    Each iteration places every target by the Kabsch fit of the assigned ones, re-assigns the particles to the
    placed targets (Hungarian) and fits again; an iteration is kept only when it lowers the cost, so the result
    never costs more than ``assignment`` kept as it is.

    Parameters
    ----------
    particles, targets : array (n, 2) and (m, 2), m >= n
        Particle positions and target points, mm.
    assignment : int array (n,)
        A starting assignment (indices into ``targets``, no index twice), e.g. that of the last play.
    max_iterations : int
        At most this many re-assignments.
    """
    p, t = _points("particles", particles), _points("targets", targets)
    current = _placement(p, t, np.asarray(assignment, dtype=np.intp), float("nan"))
    for _ in range(int(max_iterations)):
        rotation = rotation_matrix(current.angle_rad)
        trial = _placement(p, t, assign(p, t @ rotation.T + current.translation_mm), float("nan"))
        if not trial.cost_mm2 < current.cost_mm2 * (1.0 - 1e-12):
            break
        current = trial
    return current


def best_placement(particles: np.ndarray, targets: np.ndarray, previous: np.ndarray | None = None,
                   n_rotations: int = 16) -> Placement:
    """The lowest-cost placement found from ``n_rotations`` starting rotations and, when given, from the
    assignment ``previous`` refined (:func:`refine_placement`): the measure of how well particles form a shape.

    Parameters
    ----------
    particles, targets : array (n, 2) and (m, 2), m >= n
        Particle positions and target points, mm.
    previous : int array (n,), optional
        An assignment to refine as well (e.g. the best one of the last play); ignored when its length differs.
    n_rotations : int
        Starting rotations of the search (0: only ``previous``, which must then be given).
    """
    found = feasible_rotations(particles, targets, n_rotations, 0.0) if n_rotations > 0 else []
    if previous is not None and len(previous) == np.shape(particles)[0]:
        found.append(refine_placement(particles, targets, previous))
    if not found:
        raise ValueError("best_placement needs n_rotations > 0 or a previous assignment")
    return min(found, key=lambda pl: pl.cost_mm2)
