"""The planning tools of the ``plan`` learner: a regular lattice over a box with bilinear interpolation, the
sigma points of a move's spread, and value iteration (modified policy iteration) of the expected plays to a
target. Nothing here knows of plates: the transition matrices are built by the learner from what it learnt.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

__all__ = ["Lattice", "sigma_points", "solve_values"]

logger = logging.getLogger(__name__)


class Lattice:
    """A regular lattice over a box, with bilinear interpolation (positions outside are clipped to the box).

    Parameters
    ----------
    lo_mm, hi_mm : array (2,)
        Corners of the box, mm.
    spacing_mm : float
        Node spacing, mm (the last node of each axis is at ``hi`` or before it).
    """

    def __init__(self, lo_mm: np.ndarray, hi_mm: np.ndarray, spacing_mm: float) -> None:
        self.lo = np.asarray(lo_mm, float)
        self.h = float(spacing_mm)
        self.shape = tuple(int(np.floor((hi_mm[k] - self.lo[k]) / self.h + 1e-9)) + 1 for k in (1, 0))  # (ny, nx)
        ys = self.lo[1] + self.h * np.arange(self.shape[0])
        xs = self.lo[0] + self.h * np.arange(self.shape[1])
        gx, gy = np.meshgrid(xs, ys)
        self.nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)               # (S, 2), row-major over [y, x]
        self.size = len(self.nodes)

    def _axis(self, coord: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Lower node index and the upper node's weight along axis k (0 x, 1 y); the upper node is index + 1."""
        n = self.shape[1 - k]
        u = np.clip((coord - self.lo[k]) * (1.0 / self.h), 0.0, n - 1)
        i0 = np.minimum(u.astype(np.int64), max(n - 2, 0))                    # u >= 0: truncation is floor
        return i0, u - i0

    def weights(self, xy_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear interpolation of positions (..., 2): node indices and weights, each (..., 4)."""
        xy = np.asarray(xy_mm, float)
        x0, wx = self._axis(xy[..., 0], 0)
        y0, wy = self._axis(xy[..., 1], 1)
        nx = self.shape[1]
        dx = 1 if nx > 1 else 0
        dy = nx if self.shape[0] > 1 else 0
        base = y0 * nx + x0
        idx = np.empty((*base.shape, 4), np.int64)
        idx[..., 0] = base
        idx[..., 1] = base + dx
        idx[..., 2] = base + dy
        idx[..., 3] = base + dy + dx
        w = np.empty((*base.shape, 4))
        w[..., 0] = (1 - wy) * (1 - wx)
        w[..., 1] = (1 - wy) * wx
        w[..., 2] = wy * (1 - wx)
        w[..., 3] = wy * wx
        return idx, w

    def interpolate(self, value: np.ndarray, xy_mm: np.ndarray) -> np.ndarray:
        """Values (S,) at positions (..., 2) (those off the box at the nearest point of the box): array (...)."""
        idx, w = self.weights(xy_mm)
        return (value[idx] * w).sum(-1)

    def outside_mm(self, xy_mm: np.ndarray) -> np.ndarray:
        """Distance of positions (..., 2) from the box of the lattice (0 inside), mm: array (...)."""
        xy = np.asarray(xy_mm, float)
        hi = self.lo + self.h * (np.array(self.shape[::-1]) - 1)
        return np.linalg.norm(xy - np.clip(xy, self.lo, hi), axis=-1)

    def gradient(self, value: np.ndarray) -> np.ndarray:
        """Gradient of node values (S,) by central differences: array (S, 2), per mm."""
        v = value.reshape(self.shape)
        gy, gx = np.gradient(v, self.h) if min(self.shape) > 1 else (np.zeros_like(v), np.zeros_like(v))
        return np.stack([gx.ravel(), gy.ravel()], axis=1)


def sigma_points(mean_mm: np.ndarray, spread_mm: np.ndarray) -> np.ndarray:
    """The four equally weighted points ``mean +- spread`` (each axis's sign independently) that match the mean
    and the per-axis variance of a move: positions (..., 2) -> (..., 4, 2)."""
    signs = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
    return mean_mm[..., None, :] + signs * spread_mm[..., None, :]


def solve_values(matrix: sp.csr_matrix, cost: np.ndarray, target: np.ndarray, value: np.ndarray, tol: float,
                 max_updates: int, sweeps: int, max_value: float) -> tuple[np.ndarray, int, float]:
    """Expected plays to the target on a lattice, by modified policy iteration from ``value``.

    ``V = min_a [cost_a + P_a V]`` with ``V = 0`` on the target nodes and ``V <= max_value`` (the cap keeps
    nodes without a way to the target finite). Each round is one Bellman update over every note, then ``sweeps``
    evaluations of the policy it chose.

    Parameters
    ----------
    matrix : csr matrix (A S, S)
        Row ``a S + s``: probabilities of the successors of playing note a at node s (rows may sum to less than 1).
    cost : array (A, S)
        Cost of each play, plays.
    target : bool array (S,)
        Absorbing nodes with value 0.
    value : array (S,)
        Start of the iteration (the previous plan's values, or zeros).
    tol, max_updates, sweeps, max_value : float, int, int, float

    Returns
    -------
    value : array (S,)
    updates : int
        Bellman updates made.
    residual : float
        Largest change of the last update, plays.
    """
    a, s = cost.shape
    arange = np.arange(s)
    value = np.minimum(np.where(target, 0.0, value), max_value)
    keep = sp.diags((~target).astype(float))
    residual, updates = np.inf, 0
    for updates in range(1, max_updates + 1):                              # noqa: B007 (returned)
        q = cost + (matrix @ value).reshape(a, s)
        policy = q.argmin(0)
        new = np.minimum(q[policy, arange], max_value)
        new[target] = 0.0
        residual = float(np.max(np.abs(new - value)))
        value = new
        if residual < tol:
            break
        p_pi = (keep @ matrix[policy * s + arange]).tocsr()
        c_pi = np.where(target, 0.0, cost[policy, arange])
        for _ in range(sweeps):
            value = np.minimum(c_pi + p_pi @ value, max_value)
    return value, updates, residual
