"""The planning tools of the ``plan`` learner: a regular lattice over a box with bilinear interpolation and the
sigma points of a move's spread (the value iteration is :mod:`chladni_models.core.value_iteration`). Nothing here
knows of plates: the transition matrices are built by the learner from what it learnt.
"""

from __future__ import annotations

import logging

import numpy as np

__all__ = ["Lattice"]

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
        self.shape = self.grid_shape(lo_mm, hi_mm, spacing_mm)                 # (ny, nx)
        ys = self.lo[1] + self.h * np.arange(self.shape[0])
        xs = self.lo[0] + self.h * np.arange(self.shape[1])
        gx, gy = np.meshgrid(xs, ys)
        self.nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)               # (S, 2), row-major over [y, x]
        self.size = len(self.nodes)
        #: The last nodes' corner of the box, mm (positions beyond it are clipped to it).
        self.hi = self.lo + self.h * (np.array(self.shape[::-1]) - 1)
        # Per axis (x, y): the largest lattice coordinate and the largest lower node index of a cell, and the
        # offsets of a cell's four nodes from its lower one (0 along an axis of a single node).
        self._inv_h = 1.0 / self.h
        self._u_max = np.array(self.shape[::-1], float) - 1
        self._i_max = np.maximum(np.array(self.shape[::-1]) - 2, 0)
        dx = 1 if self.shape[1] > 1 else 0
        dy = self.shape[1] if self.shape[0] > 1 else 0
        self._offsets = np.array([0, dx, dy, dy + dx], np.int64)

    @staticmethod
    def grid_shape(lo_mm: np.ndarray, hi_mm: np.ndarray, spacing_mm: float) -> tuple[int, int]:
        """Nodes (ny, nx) of the lattice from ``lo_mm`` to ``hi_mm`` (2,) at ``spacing_mm``, before building it."""
        return tuple(int(np.floor((hi_mm[k] - lo_mm[k]) / spacing_mm + 1e-9)) + 1 for k in (1, 0))  # type: ignore

    def _cells(self, xy_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower node index (...) of the cell of positions (..., 2) and the four bilinear weights (..., 4) of its
        nodes (lower, +x, +y, +x+y); both axes in one pass (the per-play cost is numpy's call overhead)."""
        u = (np.asarray(xy_mm, float) - self.lo) * self._inv_h                # lattice coordinates (..., 2)
        np.maximum(u, 0.0, out=u)
        np.minimum(u, self._u_max, out=u)
        i0 = u.astype(np.int64)                                                # u >= 0: truncation is floor
        np.minimum(i0, self._i_max, out=i0)
        base = i0[..., 1] * self.shape[1] + i0[..., 0]
        gf = np.empty((*base.shape, 2, 2))                                     # (..., lower | upper, x | y)
        np.subtract(u, i0, out=gf[..., 1, :])                                  # the upper nodes' weights
        np.subtract(1.0, gf[..., 1, :], out=gf[..., 0, :])
        # [(1 - fy)(1 - fx), (1 - fy) fx, fy (1 - fx), fy fx]: the products of the y and x weights.
        w = (gf[..., :, None, 1] * gf[..., None, :, 0]).reshape(*base.shape, 4)
        return base, w

    def weights(self, xy_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear interpolation of positions (..., 2): node indices and weights, each (..., 4)."""
        base, w = self._cells(xy_mm)
        return base[..., None] + self._offsets, w

    def corners(self, value: np.ndarray) -> np.ndarray:
        """Node values (S,) gathered per cell: array (4, S), column s the values of the four nodes (in
        :meth:`weights`' order) of the cell whose lower node is s (columns of the last row and column: padding)."""
        return value[np.minimum(self._offsets[:, None] + np.arange(self.size), self.size - 1)]

    def walled_values(self, corners: np.ndarray, xy_mm: np.ndarray, wall_per_mm: float) -> np.ndarray:
        """``interpolate(value, xy) + wall_per_mm * outside_mm(xy)`` at positions given coordinate first, ``xy_mm``
        (2, ...) (x, then y), from the cell table ``corners(value)`` (4, S): array (...), the same numbers as
        those two (the same operations in the same order, per coordinate) in a third of the numpy calls. A
        play's lookahead evaluates it at the 4 A sigma points of its notes' moves, where numpy's per-call
        overhead is most of the cost."""
        lo = self.lo.reshape(2, *(1,) * (xy_mm.ndim - 1))
        u = (xy_mm - lo) * self._inv_h                                         # lattice coordinates
        np.maximum(u, 0.0, out=u)
        np.minimum(u, self._u_max.reshape(lo.shape), out=u)
        i0 = u.astype(np.int64)                                                # u >= 0: truncation is floor
        np.minimum(i0, self._i_max.reshape(lo.shape), out=i0)
        f = u - i0                                                             # the upper nodes' weights
        g = 1.0 - f
        base = i0[1] * self.shape[1] + i0[0]
        c0, c1, c2, c3 = corners
        out = c0[base] * (g[1] * g[0]) + c1[base] * (g[1] * f[0]) + c2[base] * (f[1] * g[0]) + c3[base] * (f[1] * f[0])
        beyond = xy_mm - np.minimum(np.maximum(xy_mm, lo), self.hi.reshape(lo.shape))
        if beyond.any():                             # inside the box the wall adds exactly 0
            out = out + wall_per_mm * np.sqrt(beyond[0] * beyond[0] + beyond[1] * beyond[1])
        return out

    def inside(self, xy_mm: np.ndarray) -> np.ndarray:
        """Whether positions (..., 2) lie in the box of the lattice (``outside_mm == 0``): bool array (...)."""
        xy = np.asarray(xy_mm, float)
        return ((xy >= self.lo) & (xy <= self.hi)).all(-1)

    def interpolate(self, value: np.ndarray, xy_mm: np.ndarray) -> np.ndarray:
        """Values (S,) at positions (..., 2) (those off the box at the nearest point of the box): array (...)."""
        idx, w = self.weights(xy_mm)
        return (value[idx] * w).sum(-1)

    def outside_mm(self, xy_mm: np.ndarray) -> np.ndarray:
        """Distance of positions (..., 2) from the box of the lattice (0 inside), mm: array (...)."""
        xy = np.asarray(xy_mm, float)
        beyond = xy - np.minimum(np.maximum(xy, self.lo), self.hi)
        return np.sqrt((beyond * beyond).sum(-1))

    def gradient(self, value: np.ndarray) -> np.ndarray:
        """Gradient of node values (S,) by central differences: array (S, 2), per mm."""
        v = value.reshape(self.shape)
        gy, gx = np.gradient(v, self.h) if min(self.shape) > 1 else (np.zeros_like(v), np.zeros_like(v))
        return np.stack([gx.ravel(), gy.ravel()], axis=1)


#: The signs of the four sigma points along x and y.
_SIGNS = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
_SIGNS_X, _SIGNS_Y = _SIGNS[:, 0].copy(), _SIGNS[:, 1].copy()


def sigma_points(mean_mm: np.ndarray, spread_mm: np.ndarray) -> np.ndarray:
    """The four equally weighted points ``mean +- spread`` (each axis's sign independently) that match the mean
    and the per-axis variance of a move: positions (..., 2) -> (..., 4, 2)."""
    return mean_mm[..., None, :] + _SIGNS * spread_mm[..., None, :]


def sigma_coordinates(mean_mm: np.ndarray, spread_mm: np.ndarray) -> np.ndarray:
    """:func:`sigma_points` coordinate first and point second (the same numbers): positions (..., 2) ->
    (2, 4, ...), x then y (contiguous slices for :meth:`Lattice.walled_values`)."""
    points = np.empty((2, 4, *mean_mm.shape[:-1]))
    along = (4, *(1,) * (mean_mm.ndim - 1))
    np.add(mean_mm[..., 0], _SIGNS_X.reshape(along) * spread_mm[..., 0], out=points[0])
    np.add(mean_mm[..., 1], _SIGNS_Y.reshape(along) * spread_mm[..., 1], out=points[1])
    return points
