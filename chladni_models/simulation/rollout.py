"""Batched rollouts of a reference controller on simulated plates, by the episode rules of
:mod:`chladni_models.core.task`, and their results table.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.tables import TRAJECTORY_COLUMNS
from chladni_models.core.task import (
    EVAL_MAX_PLAYS,
    RETURN_PLAYS,
    TOLERANCE_MM,
    EpisodeSummary,
    play_outcome,
    reached,
    summarise,
)
from chladni_models.simulation.simulator import Simulator

__all__ = ["ROLLOUT_MAX_BYTES", "RolloutResult", "check_rollout_memory", "rollout"]

#: The most memory the trajectories of a batch of :func:`rollout` may take, bytes (32 bytes a play of one particle:
#: 10,000 rollouts of 300 plays take 0.1 GB).
ROLLOUT_MAX_BYTES = 2e9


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
        Reward of each step (:func:`chladni_models.core.task.progress_reward`), 0 after the end.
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
        """The summary of these rollouts (:func:`chladni_models.core.task.summarise`)."""
        return summarise(self.success, self.lost, self.plays, self.rewards[:RETURN_PLAYS].sum(0), self.max_plays)

    def to_frame(self) -> pd.DataFrame:
        """The trajectories as a long table (:data:`chladni_models.core.tables.TRAJECTORY_COLUMNS`), one row per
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

    The episode rules are those of :mod:`chladni_models.core.task` (as in
    :class:`chladni_models.simulation.env.PlateEnv`): an episode ends when every particle is within
    ``tolerance_mm`` of its target or any particle leaves the plate.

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
    from chladni_models.core.progress import progress_bar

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
    for t in progress_bar(range(max_plays), desc="rollout", disable=None if progress else True, leave=False):
        if not active.any():
            positions[t + 1:] = xy
            break
        ids = np.flatnonzero(active)
        cur = xy[ids]
        chosen = np.asarray(controller.act(cur, rng), dtype=np.int64)
        new, off = simulator.step(cur, chosen)
        new, rewards[t, ids], arrived, gone = play_outcome(cur, new, off, target, tolerance_mm)
        notes[t, ids] = chosen
        xy[ids] = new
        plays[ids] += 1
        lost[ids[gone]] = True
        success[ids[arrived]] = True
        active[ids[gone | arrived]] = False
        positions[t + 1] = xy
    return RolloutResult(positions, notes, rewards, success, lost, plays, int(max_plays))
