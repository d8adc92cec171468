"""The DP optimum: the one-particle controller that knows the whole plate model, noise included.

Value iteration (:func:`chladni_models.core.value_iteration.solve_values`) on a fine lattice over the plate gives
the minimum expected number of plays to reach the target from every node and the note that achieves it; a play's
Gaussian outcome is projected onto the lattice with the expected hat-function weights of the nodes around its
mean (:func:`_axis_weights`).
"""

from __future__ import annotations

import logging
import os
import time
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.special import ndtr

from chladni_models.core.errors import InputError, OptionInputError
from chladni_models.core.task import TOLERANCE_MM, distance_to_target
from chladni_models.core.value_iteration import solve_values
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.simulator import Simulator, load_model

__all__ = ["DP_BYTES_PER_TRANSITION", "DP_GRID", "DP_MAX_BYTES", "DPController"]

logger = logging.getLogger(__name__)

#: Memory of the DP controller's transitions, bytes per node and note: up to 16 successors of 12 bytes (a
#: probability and a column index) each.
DP_BYTES_PER_TRANSITION = 16 * 12
#: The most memory the DP controller's transitions may take, bytes (52 notes: grids up to 447 nodes per axis; the
#: default 201 takes 0.4 GB).
DP_MAX_BYTES = 2e9
#: Lattice nodes per axis of the DP controller by default (``--dp-grid``).
DP_GRID = 201


def _lattice_misses_target(grid: int, target_mm: np.ndarray, tolerance_mm: float,
                           plate_size_mm: tuple[float, float]) -> str:
    """Why a DP lattice of ``grid`` nodes per axis cannot be used: no node is an arrival node; and which can."""
    def hits(n: int) -> bool:
        # The lattice node nearest to the target along each axis, computed as the lattice itself is.
        gaps = [np.abs(np.linspace(0.0, size, n) - t).min() for t, size in zip(target_mm, plate_size_mm, strict=True)]
        return bool(np.hypot(*gaps) <= tolerance_mm)

    # Nodes at most tolerance * sqrt(2) apart put one within tolerance of any point on the plate.
    always = int(np.ceil(max(plate_size_mm) / (tolerance_mm * np.sqrt(2)))) + 1
    finer = next((n for n in range(grid + 1, max(always, grid + 1) + 1) if hits(n)), max(always, grid + 1))
    return (f"the DP lattice of {grid}x{grid} nodes has no node within {tolerance_mm:g} mm of the target "
            f"({target_mm[0]:g}, {target_mm[1]:g}) mm; the next finer lattice that has one is {finer}x{finer}, and "
            f"every lattice of {always} or more nodes per axis has one")


def _axis_weights(mu: np.ndarray, sigma: np.ndarray, n: int, length: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Expected hat-function weights of ``N(mu, sigma^2)`` on the nodes ``k * h`` (``h = length / (n - 1)``).

    Returns node indices (M, 4) and weights (M, 4) for the 4 nodes around ``mu`` (weights of nodes off the grid
    are 0), and the probability (M,) that the coordinate stays in ``[0, length]``, to which the weights sum.
    The edge nodes carry half hats (mass beyond the edge is the loss). Exact while the Gaussian lies within
    the window, i.e. for ``sigma`` up to about ``h/3``; wider noise is truncated to the window and the
    weights rescaled to the stay probability.
    """
    h = length / (n - 1)
    u = mu / h  # in units of the node spacing
    sig = np.maximum(np.nan_to_num(sigma, nan=0.0) / h, 1e-6)
    k0 = np.clip(np.floor(u), -2, n)
    # d = (mu - a) / h for the nodes a = k0-2 .. k0+3, whose G = E[(X - a)+] give the hats of k0-1 .. k0+2.
    d = (u - k0)[:, None] - np.arange(-2.0, 4.0)
    z = d / sig[:, None]
    g = ndtr(z)
    g *= d
    z *= z
    z *= -0.5
    np.exp(z, out=z)
    z *= sig[:, None] / np.sqrt(2 * np.pi)
    g += z
    w = g[:, 1:-1] * -2.0
    w += g[:, :-2]
    w += g[:, 2:]
    k0 = k0.astype(np.int64)
    idx = k0[:, None] + np.arange(-1, 3)
    # The edge nodes carry half hats (the plate ends there): E[hat(U) 1{0 <= U <= n-1}] from the same G.
    last = n - 1
    p_left = ndtr(u / sig)  # P(U >= 0)
    p_right = ndtr((u - last) / sig)  # P(U > n - 1)
    for edge in (0, last):  # only the few rows whose window holds an edge node
        rows, cols = np.nonzero(idx == edge)
        if rows.size == 0:
            continue
        if edge == 0:
            w[rows, cols] = p_left[rows] - g[rows, cols + 1] + g[rows, cols + 2]
        else:
            w[rows, cols] = g[rows, cols] - g[rows, cols + 1] - p_right[rows]
    valid = (idx >= 0) & (idx <= last)
    np.maximum(w, 0.0, out=w)
    w *= valid
    p_in = p_left - p_right
    total = w.sum(1)
    ok = total > 1e-300
    scale = np.divide(p_in, total, out=np.zeros_like(total), where=ok)
    w *= scale[:, None]
    p_in *= ok
    np.clip(idx, 0, n - 1, out=idx)
    return idx, w, p_in


class DPController:
    """The optimal one-particle controller for a known model, by value iteration on a fine grid.

    The state is the particle's position on a ``grid x grid`` lattice over the plate. Playing note ``a`` at
    ``p`` sends the particle to ``N(p + d_a(p), diag(s_a(p)^2))`` (mean and per-axis noise std of the model);
    that distribution is projected onto the lattice with the expected bilinear (hat-function) weights of the
    4x4 nodes around the mean, and its mass off the plate is the probability of losing the particle. Grid
    nodes within ``tolerance_mm`` of the target are absorbing with value 0. The value solves

    ``V(p) = min_a [1 + loss_cost * P_a(lost | p) + sum_q P_a(q | p) V(q)]``,

    the minimum expected number of plays to reach the target, a lost particle counting ``loss_cost`` plays.
    It is found by modified policy iteration (a Bellman update over all notes, then ``sweeps`` updates of
    the current policy) from ``V = 0``, which increases monotonically to the fixed point.

    Parameters
    ----------
    model : PlateModel or path
        The plate model.
    target_mm : (x, y)
        Target, mm.
    tolerance_mm : float
        Arrival radius, mm.
    grid : int
        Nodes per axis (at least 201 for the lab's 50 mm plate: 0.25 mm spacing).
    loss_cost : float
        Cost of losing the particle over an edge, in plays.
    tol : float
        Stop when the Bellman update changes no value by more than this many plays.
    max_iterations : int
        Bellman updates at most.
    sweeps : int
        Policy-evaluation sweeps between Bellman updates.
    progress : bool
        Show progress bars (stderr, TTY only) while the transitions are built and while the value is solved.

    Attributes
    ----------
    x_mm, y_mm : array (grid,)
        Lattice coordinates, mm.
    value : array (grid, grid)
        Minimum expected plays to the target from each node, indexed ``[y, x]``.
    policy : int array (grid, grid)
        The note achieving it (-1 on the target nodes).
    iterations : int
        Bellman updates made; ``residual`` the last change; ``solve_seconds`` the wall time of the solve.

    Raises
    ------
    InputError
        A model without any node with data, a lattice with no node within ``tolerance_mm`` of the target (the
        message names the next finer lattice that has one), or one whose transitions would take more than
        :data:`DP_MAX_BYTES`; a ``ValueError`` for other bad parameters.
    """

    def __init__(self, model: PlateModel | str | os.PathLike[str], target_mm: Any,
                 tolerance_mm: float = TOLERANCE_MM, grid: int = DP_GRID, loss_cost: float = 1000.0, tol: float = 1e-3,
                 max_iterations: int = 500, sweeps: int = 30, progress: bool = False) -> None:
        from chladni_models.core.progress import progress_bar

        t0 = time.perf_counter()
        model = load_model(model)
        target = np.asarray(target_mm, dtype=float).reshape(-1)
        if target.shape != (2,):
            raise ValueError("the DP controller moves one particle: target_mm must be one (x, y)")
        if grid < 3:
            raise ValueError("grid needs at least 3 nodes per axis")
        if not (np.isfinite(tolerance_mm) and tolerance_mm > 0):
            raise ValueError(f"tolerance_mm must be positive, got {tolerance_mm}")
        if not np.all(np.isfinite(target) & (target >= 0) & (target <= model.plate_size_mm)):
            raise ValueError(f"target_mm must lie on the {model.plate_size_mm[0]:g}x{model.plate_size_mm[1]:g} mm "
                             f"plate, got {target.tolist()}")
        need = model.n_notes * grid * grid * DP_BYTES_PER_TRANSITION
        if need > DP_MAX_BYTES:
            largest = int(np.sqrt(DP_MAX_BYTES / (model.n_notes * DP_BYTES_PER_TRANSITION)))
            raise InputError(None, f"the DP lattice of {grid}x{grid} nodes: its transitions for {model.n_notes} notes "
                                   f"would take {need / 1e9:.1f} GB (at most {DP_MAX_BYTES / 1e9:g} GB, "
                                   f"{largest}x{largest} nodes)")
        self.model = model
        self.target_mm = target
        self.tolerance_mm = float(tolerance_mm)
        self.loss_cost = float(loss_cost)
        self.n_notes = model.n_notes
        width, height = model.plate_size_mm
        self.plate_size_mm = (width, height)
        self.grid = int(grid)
        self.x_mm = np.linspace(0.0, width, grid)
        self.y_mm = np.linspace(0.0, height, grid)
        self._fields = Simulator(model, noise="none", dtype=np.float64)
        gx, gy = np.meshgrid(self.x_mm, self.y_mm)
        nodes = np.stack([gx.ravel(), gy.ravel()], axis=-1)  # (S, 2), row-major over [y, x]
        s = nodes.shape[0]
        self._target_nodes = distance_to_target(nodes, target) <= self.tolerance_mm
        if not self._target_nodes.any():
            raise OptionInputError("DPController.grid",
                                   _lattice_misses_target(self.grid, target, self.tolerance_mm, (width, height)))
        counts, cols, vals = [], [], []
        cost = np.empty((self.n_notes, s))
        for a in progress_bar(range(self.n_notes), desc="dp transitions", unit="note", leave=False,
                      disable=None if progress else True):
            idx, w, p_in = self._successors(nodes, a)
            keep = w > 1e-9  # mass below this is dropped (at most 1.6e-8 per row)
            counts.append(keep.sum(1))
            cols.append(idx[keep])  # row-major: the entries of each row stay together, rows in order
            vals.append(w[keep])
            cost[a] = 1.0 + self.loss_cost * (1.0 - p_in)
        indptr = np.concatenate([[0], np.cumsum(np.concatenate(counts))])
        index_type = np.int32 if indptr[-1] < 2**31 else np.int64
        indptr = indptr.astype(index_type)
        columns = np.concatenate(cols).astype(index_type, copy=False)
        self._matrix = sp.csr_matrix((np.concatenate(vals), columns, indptr), shape=(self.n_notes * s, s))
        self._cost = cost
        build = time.perf_counter() - t0
        solution = solve_values(self._matrix, self._cost, self._target_nodes, tol=tol, max_updates=max_iterations,
                                sweeps=sweeps, progress=progress, desc="dp solve")
        if solution.residual >= tol:
            logger.warning("DP value iteration stopped after %d updates with residual %.3g plays",
                           solution.updates, solution.residual)
        self.iterations, self.residual = solution.updates, solution.residual
        value, policy = solution.value, solution.policy
        self._value_flat = value
        self.value = value.reshape(grid, grid)
        self.policy = policy.reshape(grid, grid)
        self.solve_seconds = time.perf_counter() - t0
        logger.info("DP on %dx%d nodes x %d notes (%d transitions): built in %.1f s, solved in %.1f s "
                    "(%d Bellman updates, residual %.2g)", grid, grid, self.n_notes, self._matrix.nnz, build,
                    self.solve_seconds - build, self.iterations, self.residual)

    def _successors(self, xy: np.ndarray, note: int | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Successor nodes (M, 16), probabilities (M, 16) and stay-on-plate probability (M,) of one play."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 1, 2)
        notes = np.broadcast_to(np.asarray(note), xy.shape[:1])
        mean = self._fields.mean_displacement(xy, notes)[:, 0]
        std = self._fields.noise_std(xy, notes)[:, 0]
        mu = xy[:, 0] + mean
        bad = ~np.isfinite(mu).all(-1)
        mu = np.where(bad[:, None], -1e9, mu)  # no data (or off the plate): certain loss
        width, height = self.plate_size_mm
        ix, wx, px = _axis_weights(mu[:, 0], std[:, 0], self.grid, width)
        iy, wy, py = _axis_weights(mu[:, 1], std[:, 1], self.grid, height)
        idx = (iy.astype(np.int32)[:, :, None] * np.int32(self.grid) + ix.astype(np.int32)[:, None, :]).reshape(-1, 16)
        w = (wy[:, :, None] * wx[:, None, :]).reshape(-1, 16)
        return idx, w, px * py

    def q_values(self, xy_mm: Any) -> np.ndarray:
        """Expected plays to the target after playing each note at positions (M, 2): array (M, n_notes)."""
        xy = np.asarray(xy_mm, dtype=float).reshape(-1, 2)
        m = xy.shape[0]
        k = self.n_notes
        pts = np.repeat(xy, k, axis=0)
        notes = np.tile(np.arange(k), m)
        idx, w, p_in = self._successors(pts, notes)
        q = 1.0 + self.loss_cost * (1.0 - p_in) + (w * self._value_flat[idx]).sum(-1)
        return q.reshape(m, k)

    def value_at(self, xy_mm: Any) -> np.ndarray:
        """The value (expected plays) interpolated bilinearly at positions (..., 2): array (...), NaN off the plate."""
        from scipy.interpolate import RegularGridInterpolator

        interp = RegularGridInterpolator((self.y_mm, self.x_mm), self.value, bounds_error=False, fill_value=np.nan)
        xy = np.asarray(xy_mm, dtype=float)
        return interp(xy.reshape(-1, 2)[:, ::-1]).reshape(xy.shape[:-1])

    def act(self, xy_mm: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Optimal notes (B,) for positions (B, 1, 2): one-step lookahead on the value."""
        xy = np.asarray(xy_mm, dtype=float)
        if xy.ndim != 3 or xy.shape[1] != 1:
            raise ValueError(f"the DP controller moves one particle: positions must be (B, 1, 2), got {xy.shape}")
        return self.q_values(xy[:, 0]).argmin(-1)
