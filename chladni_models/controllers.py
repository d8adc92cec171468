"""Reference controllers that set the yardstick for learners: random, greedy on the mean field, and the DP optimum.

Every controller has ``act(xy_mm, rng) -> notes``: positions of a batch of plates ``(B, P, 2)`` in mm in, one
note index per plate ``(B,)`` out. :func:`rollout` runs a controller on a batch of simulated plates.

- :class:`RandomController` plays a uniformly random note.
- :class:`GreedyController` knows the mean field and plays the note that minimises the summed squared
  distance of the particles to their targets after one play (for one particle: the largest progress).
- :class:`DPController` (one particle) knows the whole model, noise included: value iteration on a fine grid
  over the plate gives the minimum expected number of plays to reach the target from every grid point and
  the policy that achieves it.

Why this module is long: the three controllers and :func:`rollout` are one yardstick, read together (the same
protocol, the same episode rules, the memory guards of the DP lattice and of the rollouts' trajectories beside
what they guard); the seam along which it would split is the DP controller, two thirds of it.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pandas as pd
import scipy.sparse as sp
from scipy.special import ndtr

from .errors import InputError
from .plate_model import PlateModel
from .simulator import Simulator, load_model
from .tables import TRAJECTORY_COLUMNS
from .task import (
    EVAL_MAX_PLAYS,
    RETURN_PLAYS,
    TOLERANCE_MM,
    EpisodeSummary,
    distance_to_target,
    episode_end,
    keep_last_known,
    progress_reward,
    reached,
    summarise,
)

__all__ = ["CONTROLLERS", "DP_BYTES_PER_TRANSITION", "DP_MAX_BYTES", "ROLLOUT_MAX_BYTES", "Controller",
           "DPController", "GreedyController", "RandomController", "RolloutResult", "check_rollout_memory",
           "make_controller", "rollout"]

logger = logging.getLogger(__name__)

#: Names accepted by :func:`make_controller` (and ``chladni simulate --controller``).
CONTROLLERS = ("random", "greedy", "dp")
#: Memory of the DP controller's transitions, bytes per node and note: up to 16 successors of 12 bytes (a
#: probability and a column index) each.
DP_BYTES_PER_TRANSITION = 16 * 12
#: The most memory the DP controller's transitions may take, bytes (52 notes: grids up to 447 nodes per axis; the
#: default 201 takes 0.4 GB).
DP_MAX_BYTES = 2e9
#: The most memory the trajectories of a batch of :func:`rollout` may take, bytes (32 bytes a play of one particle:
#: 10,000 rollouts of 300 plays take 0.1 GB).
ROLLOUT_MAX_BYTES = 2e9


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
                 tolerance_mm: float = TOLERANCE_MM, grid: int = 201, loss_cost: float = 1000.0, tol: float = 1e-3,
                 max_iterations: int = 500, sweeps: int = 30, progress: bool = False) -> None:
        from tqdm import tqdm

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
            raise InputError(None, _lattice_misses_target(self.grid, target, self.tolerance_mm, (width, height)))
        counts, cols, vals = [], [], []
        cost = np.empty((self.n_notes, s))
        for a in tqdm(range(self.n_notes), desc="dp transitions", unit="note", leave=False,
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
        value, policy = self._solve(tol, max_iterations, sweeps, progress)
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

    def _solve(self, tol: float, max_iterations: int, sweeps: int, progress: bool) -> tuple[np.ndarray, np.ndarray]:
        from tqdm import tqdm

        s = self._target_nodes.size
        k = self.n_notes
        target = self._target_nodes
        value = np.zeros(s)
        arange = np.arange(s)
        policy = np.zeros(s, dtype=np.int64)
        self.residual = np.inf
        self.iterations = 0
        # No total: the cap max_iterations is rarely reached (the residual falls below tol long before), so the bar
        # counts Bellman updates and shows the residual, the measure of how far the solve still has to go.
        bar = tqdm(range(1, max_iterations + 1), total=float("inf"), desc="dp solve", unit=" update", leave=False,
                   disable=None if progress else True)
        for it in bar:
            q = self._cost + (self._matrix @ value).reshape(k, s)
            policy = q.argmin(0)
            new = q[policy, arange]
            new[target] = 0.0
            self.residual = float(np.max(np.abs(new - value)))
            value = new
            self.iterations = it
            bar.set_postfix_str(f"residual {self.residual:.3g} plays (stops below {tol:g})", refresh=False)
            if self.residual < tol:
                break
            rows = policy * s + arange
            p_pi = self._matrix[rows]
            c_pi = self._cost[policy, arange]
            c_pi[target] = 0.0
            keep = sp.diags((~target).astype(float))
            p_pi = (keep @ p_pi).tocsr()
            for _ in range(sweeps):
                value = c_pi + p_pi @ value
        else:
            logger.warning("DP value iteration stopped after %d updates with residual %.3g plays",
                           self.iterations, self.residual)
        bar.close()
        policy = np.where(target, -1, policy)
        return value, policy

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


@dataclass
class RolloutResult:
    """Outcome of :func:`rollout` for B plates of P particles over at most T plays.

    Attributes
    ----------
    positions_mm : array (T + 1, B, P, 2)
        Positions before each step (row 0: the start); rows after a plate's episode ended repeat its last
        positions.
    notes : int array (T, B)
        Note played at each step, -1 after the episode ended.
    rewards : array (T, B)
        Reward of each step (:func:`chladni_models.task.progress_reward`), 0 after the end.
    success : bool array (B,)
        Every particle reached tolerance of its target.
    lost : bool array (B,)
        A particle left the plate.
    plays : int array (B,)
        Plays made (for a success: plays to the target).
    max_plays : int
        The play limit T.
    """

    positions_mm: np.ndarray
    notes: np.ndarray
    rewards: np.ndarray
    success: np.ndarray
    lost: np.ndarray
    plays: np.ndarray
    max_plays: int

    def summary(self) -> EpisodeSummary:
        """The summary of these rollouts (:func:`chladni_models.task.summarise`)."""
        return summarise(self.success, self.lost, self.plays, self.rewards[:RETURN_PLAYS].sum(0), self.max_plays)

    def to_frame(self) -> pd.DataFrame:
        """The trajectories as a long table (:data:`chladni_models.tables.TRAJECTORY_COLUMNS`), one row per
        rollout, step and particle.

        Row ``step`` holds the positions before play ``step + 1``, the note of that play and its reward; the last
        row of a rollout (its final positions) has ``note = -1`` and ``reward = NaN``.
        """
        t_max, _, p, _ = self.positions_mm.shape
        plays = self.plays
        valid = np.arange(t_max)[:, None] <= plays[None, :]  # (T+1, B)
        tt, bb = np.nonzero(valid)
        order = np.lexsort((tt, bb))
        tt, bb = tt[order], bb[order]
        xy = self.positions_mm[tt, bb]  # (R, P, 2)
        played = tt < plays[bb]
        note = np.where(played, self.notes[np.minimum(tt, t_max - 2), bb], -1)
        reward = np.where(played, self.rewards[np.minimum(tt, t_max - 2), bb], np.nan)
        return pd.DataFrame({
            "rollout": np.repeat(bb, p).astype(np.int64),
            "step": np.repeat(tt, p).astype(np.int64),
            "particle": np.tile(np.arange(p), tt.size).astype(np.int64),
            "x_mm": xy[..., 0].ravel(),
            "y_mm": xy[..., 1].ravel(),
            "note": np.repeat(note, p).astype(np.int64),
            "reward": np.repeat(reward, p),
            "success": np.repeat(self.success[bb], p),
            "lost": np.repeat(self.lost[bb], p),
        }, columns=list(TRAJECTORY_COLUMNS))


def check_rollout_memory(rollouts: int, max_plays: int, n_particles: int) -> None:
    """Refuse a batch of :func:`rollout` whose trajectories (every rollout's positions, notes and rewards after
    every play, all kept) would take more than :data:`ROLLOUT_MAX_BYTES`.

    Raises
    ------
    InputError
        Naming the rollouts, the plays and the memory they would take.
    """
    need = (max_plays + 1) * rollouts * n_particles * 16 + max_plays * rollouts * 16
    if need > ROLLOUT_MAX_BYTES:
        raise InputError(None, f"{rollouts} rollouts of up to {max_plays} plays would keep {need / 1e9:.1f} GB of "
                               f"trajectories (at most {ROLLOUT_MAX_BYTES / 1e9:g} GB): fewer rollouts or plays")


def rollout(simulator: Simulator, controller: Any, start_mm: Any, target_mm: Any,
            tolerance_mm: float = TOLERANCE_MM, max_plays: int = EVAL_MAX_PLAYS, rng: np.random.Generator | None = None,
            progress: bool = False) -> RolloutResult:
    """Run ``controller`` on a batch of simulated plates until success, loss or ``max_plays``.

    The episode rules are those of :mod:`chladni_models.task` (as in :class:`chladni_models.envs.PlateEnv`): an
    episode ends when every particle is within ``tolerance_mm`` of its target or any particle leaves the plate.

    Parameters
    ----------
    simulator : Simulator
        The transition model (its random stream draws the noise).
    controller : Controller
        Picks a note per plate.
    start_mm : array (B, P, 2)
        Start positions, mm.
    target_mm : array (P, 2)
        Targets, mm.
    tolerance_mm, max_plays : float, int
        Arrival radius (mm) and step limit.
    rng : numpy Generator, optional
        Randomness of the controller (default: the simulator's stream).
    progress : bool
        Show a progress bar on stderr.

    Raises
    ------
    InputError
        The trajectories would take more than :data:`ROLLOUT_MAX_BYTES`.
    """
    from tqdm import tqdm

    rng = simulator.rng if rng is None else rng
    xy = np.array(start_mm, dtype=float)
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"start_mm must be (B, P, 2), got {xy.shape}")
    target = np.asarray(target_mm, dtype=float).reshape(-1, 2)
    b = xy.shape[0]
    check_rollout_memory(b, max_plays, xy.shape[1])
    positions = np.empty((max_plays + 1, *xy.shape))
    positions[0] = xy
    notes = np.full((max_plays, b), -1, dtype=np.int64)
    rewards = np.zeros((max_plays, b))
    success = reached(xy, target, tolerance_mm)
    lost = np.zeros(b, dtype=bool)
    plays = np.zeros(b, dtype=np.int64)
    active = ~success
    for t in tqdm(range(max_plays), desc="rollout", disable=None if progress else True, leave=False):
        if not active.any():
            positions[t + 1:] = xy
            break
        ids = np.flatnonzero(active)
        cur = xy[ids]
        chosen = np.asarray(controller.act(cur, rng), dtype=np.int64)
        new, off = simulator.step(cur, chosen)
        new = keep_last_known(cur, new)
        rewards[t, ids] = progress_reward(cur, new, target)
        notes[t, ids] = chosen
        xy[ids] = new
        plays[ids] += 1
        arrived, gone = episode_end(new, off, target, tolerance_mm)
        lost[ids[gone]] = True
        success[ids[arrived]] = True
        active[ids[gone | arrived]] = False
        positions[t + 1] = xy
    return RolloutResult(positions, notes, rewards, success, lost, plays, int(max_plays))
