"""The episode rules of the lab's task, in one place: what is asked, what a play earns, when an episode ends.

A task moves ``P`` particles on a plate to their targets by playing notes. Every part of the toolkit that
plays episodes (the Gymnasium environment, the reference controllers' batched rollouts, the learners'
interaction loop, the command line) takes its rules from here, so they cannot drift apart:

- :class:`Task`: the targets, the arrival tolerance, the plate size and the nominal start;
- :func:`progress_reward`: the paper's reward of one play (Eq. 7-8);
- :func:`reached` and :func:`episode_end`: arrival (every particle within tolerance) and loss (a particle off
  the plate), the two ways an episode ends before its play limit; :func:`ended_lost`, the loss read back from
  a recorded episode's ends; :data:`RIG_LOST_PLAYS`, when a particle the camera no longer sees counts as lost;
- :func:`keep_last_known`: a particle the plate reports no position for keeps its last known one;
- :func:`play_outcome`: one play by these rules (where the particles are, the reward, arrival and loss);
- :func:`draw_starts`: the start positions of an episode for every start mode;
- :func:`summarise`: the summary of a set of episodes (:class:`EpisodeSummary`, one key set everywhere);
- the protocol's defaults: plays per training episode and per evaluation, the training start mode, and how
  often and how widely a training run evaluates its greedy policy.

This module sits on the lowest floor of the package: it imports numpy and nothing of the package, so the
learners (which must not see the simulator or the plate model) can use the same rules as the simulator.

Coordinates are mm, origin at the plate's top-left corner as the camera sees it, x right, y down.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = [
    "EVAL_EVERY",
    "EVAL_MAX_PLAYS",
    "EVAL_ROLLOUTS",
    "RIG_LOST_PLAYS",
    "START_MODES",
    "TOLERANCE_MM",
    "TRAIN_MAX_PLAYS",
    "TRAIN_START_MODE",
    "EpisodeSummary",
    "Task",
    "as_positions",
    "distance_to_target",
    "draw_starts",
    "ended_lost",
    "episode_end",
    "keep_last_known",
    "play_outcome",
    "progress_reward",
    "reached",
    "summarise",
]

#: Default arrival radius, mm (the paper's task).
TOLERANCE_MM = 1.5
#: Plays per training episode (the paper's episodes of 110 plays).
TRAIN_MAX_PLAYS = 110
#: Plays per evaluation rollout at most (a policy or controller that needs more has failed the task).
EVAL_MAX_PLAYS = 300
#: How an episode's start positions are chosen (see :func:`draw_starts`).
START_MODES = ("fixed", "box", "uniform")
#: Training starts are drawn in the box between start and target (the paper's protocol); evaluations start at
#: the nominal start (``"fixed"``).
TRAIN_START_MODE = "box"
#: A training run evaluates its greedy policy after every this many episodes (0: never) ...
EVAL_EVERY = 5
#: ... in this many rollouts from the nominal start.
EVAL_ROLLOUTS = 10
#: On a rig, a particle the tracker has not seen for this many plays in a row counts as off the plate.
RIG_LOST_PLAYS = 3
#: Return of an episode is summed over its first this many plays (the paper's Fig. 4c).
RETURN_PLAYS = 60

# A start draw with every particle already within tolerance is redrawn at most this many times.
_MAX_REDRAWS = 1000


def as_positions(value: Any, name: str) -> np.ndarray:
    """Positions ``[(x, y), ...]`` in mm as a finite float array (P, 2); one ``(x, y)`` gives (1, 2).

    Raises
    ------
    ValueError
        When ``value`` is not a non-empty list of finite (x, y) pairs; the message names ``name``.
    """
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1 and arr.size == 2:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name} must be a list of (x, y) positions in mm, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


@dataclass(frozen=True)
class Task:
    """What the user asks for: targets and tolerance (known on the real rig too), plus the plate size.

    Parameters
    ----------
    target_mm : array (P, 2)
        Target of each particle, mm.
    tolerance_mm : float
        Success when every particle is within this distance of its target, mm.
    plate_size_mm : (float, float)
        Plate width and height, mm.
    start_mm : array (P, 2), optional
        The nominal start, mm (the evaluation start; learners also use it to place goals and probe states).
    """

    target_mm: np.ndarray
    tolerance_mm: float
    plate_size_mm: tuple[float, float]
    start_mm: np.ndarray | None = None

    @property
    def n_particles(self) -> int:
        """Number of particles P."""
        return int(np.asarray(self.target_mm).reshape(-1, 2).shape[0])

    def check(self) -> Task:
        """This task, after checking it (returns ``self``).

        Raises
        ------
        ValueError
            A target or start off the plate, start and target of different lengths, or a tolerance that is not
            a positive number; the message says which.
        """
        target = as_positions(self.target_mm, "target")
        width, height = self.plate_size_mm
        if not (np.isfinite(self.tolerance_mm) and self.tolerance_mm > 0):
            raise ValueError(f"tolerance_mm must be positive, got {self.tolerance_mm}")
        points = [("target", target)]
        if self.start_mm is not None:
            start = as_positions(self.start_mm, "start")
            if start.shape != target.shape:
                raise ValueError(f"start has {start.shape[0]} positions for {target.shape[0]} targets")
            points.append(("start", start))
        for name, arr in points:
            if not np.all((arr >= 0) & (arr <= (width, height))):
                raise ValueError(f"{name} positions must lie on the {width:g}x{height:g} mm plate")
        return self

    def box(self, margin_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """The manipulation box of each particle: corners ``lo, hi`` (P, 2) of the box spanned by its start and
        target (the target alone without a start), widened by ``margin_mm`` and clipped to the plate."""
        target = np.asarray(self.target_mm, float).reshape(-1, 2)
        start = target if self.start_mm is None else np.asarray(self.start_mm, float).reshape(-1, 2)
        size = np.asarray(self.plate_size_mm, float)
        lo = np.clip(np.minimum(start, target) - margin_mm, 0.0, size)
        hi = np.clip(np.maximum(start, target) + margin_mm, 0.0, size)
        return lo, hi

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"target_mm": np.asarray(self.target_mm, float).reshape(-1, 2).tolist(),
                "tolerance_mm": float(self.tolerance_mm),
                "plate_size_mm": [float(v) for v in self.plate_size_mm],
                "start_mm": None if self.start_mm is None else np.asarray(self.start_mm, float).reshape(-1, 2).tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Task:
        """Inverse of :meth:`to_dict`."""
        return cls(np.asarray(d["target_mm"], float), float(d["tolerance_mm"]), tuple(d["plate_size_mm"]),
                   None if d.get("start_mm") is None else np.asarray(d["start_mm"], float))

    @classmethod
    def from_env(cls, env: Any, target_mm: Any, tolerance_mm: float, start_mm: Any = None) -> Task:
        """The task with the plate size taken from the bounds of ``env.observation_space``."""
        space = env.observation_space
        high = np.asarray(space.high, float).reshape(-1, 2)
        low = np.asarray(space.low, float).reshape(-1, 2)
        if not (np.all(np.isfinite(high)) and np.all(np.isfinite(low))):
            raise ValueError("the observation space has no finite bounds: cannot scale inputs to the plate")
        size = (float(high[:, 0].max() - low[:, 0].min()), float(high[:, 1].max() - low[:, 1].min()))
        target = np.asarray(target_mm, float).reshape(-1, 2)
        return cls(target, float(tolerance_mm), size,
                   None if start_mm is None else np.asarray(start_mm, float).reshape(-1, 2))


# ---------------------------------------------------------------------------------------------- rules of a play
def distance_to_target(xy_mm: Any, target_mm: Any) -> np.ndarray:
    """Euclidean distance of every particle to its target: positions (..., P, 2), targets broadcastable to
    them -> array (..., P) in mm."""
    diff = np.asarray(xy_mm, dtype=float) - np.asarray(target_mm, dtype=float)
    return np.hypot(diff[..., 0], diff[..., 1])


def reached(xy_mm: Any, target_mm: Any, tolerance_mm: float) -> np.ndarray:
    """True where every particle is within ``tolerance_mm`` of its target; positions (..., P, 2) -> (...)."""
    return np.all(distance_to_target(xy_mm, target_mm) <= tolerance_mm, axis=-1)


def progress_reward(xy_before_mm: Any, xy_after_mm: Any, target_mm: Any) -> np.ndarray:
    """Reward of one play (the lab's paper, Eq. 7-8): progress of every particle towards its target, summed.

    Per particle, the signed length of the projection of its displacement ``after - before`` onto the unit
    vector from ``before`` to its target; a particle exactly on its target contributes 0.

    Parameters
    ----------
    xy_before_mm, xy_after_mm : array (..., P, 2)
        Positions before and after the play, mm.
    target_mm : array (P, 2) or (..., P, 2)
        Target (any goal) of each particle, mm.

    Returns
    -------
    array (...)
        Reward in mm, summed over the ``P`` particles.
    """
    before = np.asarray(xy_before_mm, dtype=float)
    to_target = np.asarray(target_mm, dtype=float) - before
    dist = np.hypot(to_target[..., 0], to_target[..., 1])
    disp = np.asarray(xy_after_mm, dtype=float) - before
    along = np.einsum("...i,...i->...", disp, to_target)
    per_particle = np.divide(along, dist, out=np.zeros_like(along), where=dist > 0)
    return per_particle.sum(axis=-1)


def keep_last_known(before_mm: Any, after_mm: Any) -> np.ndarray:
    """Positions after a play, with a particle that has none (NaN) kept where it was before the play.

    A particle sent into a cell of the plate model without data (NaN fields, e.g. a hole in a fitted plate),
    or one a rig's camera did not see, has no next position: it keeps its last known one, so the reward stays
    finite (it contributes 0 for that particle) and observations stay on the plate.

    Parameters
    ----------
    before_mm, after_mm : array (..., P, 2)
        Positions before and after the play, mm.

    Returns
    -------
    array (..., P, 2)
        ``after_mm`` with the rows of particles without a finite position replaced by ``before_mm``.
    """
    after = np.asarray(after_mm, dtype=float)
    return np.where(np.isfinite(after).all(axis=-1, keepdims=True), after, np.asarray(before_mm, dtype=float))


def episode_end(xy_mm: Any, off_plate: Any, target_mm: Any, tolerance_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """How a play ends an episode: ``(arrived, lost)``, bool arrays of the batch shape (...).

    ``lost``: a particle left the plate (``off_plate`` (..., P)); ``arrived``: every particle within
    ``tolerance_mm`` of its target and none lost. Either ends the episode (``terminated`` in Gymnasium terms).
    """
    lost = np.asarray(off_plate, dtype=bool).any(axis=-1)
    return reached(xy_mm, target_mm, tolerance_mm) & ~lost, lost


def play_outcome(before_mm: Any, after_mm: Any, off_plate: Any, target_mm: Any,
                 tolerance_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One play by the episode rules: ``(xy_mm, reward, arrived, lost)``.

    ``xy_mm`` (..., P, 2): the positions after the play, a particle reported without one kept where it was
    (:func:`keep_last_known`); ``reward`` (...): :func:`progress_reward` of the move; ``arrived`` and ``lost``
    (...): :func:`episode_end`. The environment, the vector environment and the batched rollouts all step by
    this rule.
    """
    xy = keep_last_known(before_mm, after_mm)
    arrived, lost = episode_end(xy, off_plate, target_mm, tolerance_mm)
    return xy, progress_reward(before_mm, xy, target_mm), arrived, lost


def ended_lost(terminal: Any, next_xy_mm: Any, goal_mm: Any, tolerance_mm: float) -> np.ndarray:
    """Which recorded plays lost a particle: those that ended their episode (``terminal``, (n,)) without
    arriving (:func:`episode_end`'s two ends read back from the transitions a learner keeps), bool (n,)."""
    return np.asarray(terminal, dtype=bool) & ~reached(next_xy_mm, goal_mm, tolerance_mm)


# ---------------------------------------------------------------------------------------------- starts
def draw_starts(rng: np.random.Generator, mode: str, start_mm: Any, target_mm: Any, tolerance_mm: float,
                plate_size_mm: tuple[float, float], n: int | None = None) -> np.ndarray:
    """Start positions of episodes, mm: (P, 2) for one episode (``n`` None) or (n, P, 2).

    Parameters
    ----------
    rng : numpy Generator
        The source of every draw.
    mode : {"fixed", "box", "uniform"}
        ``"fixed"``: ``start_mm`` itself (no draw). ``"box"``: each particle uniformly in the axis-aligned box
        spanned by its start and its target (the paper's training protocol). ``"uniform"``: uniformly over the
        plate. A draw with every particle already within tolerance of its target is redrawn.
    start_mm : array (P, 2) or None
        Nominal start (needed for ``"fixed"`` and ``"box"``).
    target_mm : array (P, 2)
    tolerance_mm : float
    plate_size_mm : (width, height)
    n : int, optional
        Number of episodes; None draws one.
    """
    if mode not in START_MODES:
        raise ValueError(f"start mode must be one of {', '.join(START_MODES)}, got {mode!r}")
    target = np.asarray(target_mm, dtype=float).reshape(-1, 2)
    shape = (1 if n is None else int(n), *target.shape)
    if mode in ("fixed", "box") and start_mm is None:
        raise ValueError(f"start mode {mode!r} needs a start position")
    if mode == "fixed":
        starts = np.broadcast_to(np.asarray(start_mm, dtype=float).reshape(target.shape), shape).copy()
        return starts[0] if n is None else starts
    if mode == "box":
        start = np.asarray(start_mm, dtype=float).reshape(target.shape)
        lo, hi = np.minimum(start, target), np.maximum(start, target)
    else:
        lo = np.zeros(target.shape)
        hi = np.broadcast_to(np.asarray(plate_size_mm, dtype=float), target.shape)
    starts = rng.uniform(lo, hi, size=shape)
    for _ in range(_MAX_REDRAWS):
        done = reached(starts, target, tolerance_mm)
        if not done.any():
            break
        starts[done] = rng.uniform(lo, hi, size=(int(done.sum()), *target.shape))
    return starts[0] if n is None else starts


# ---------------------------------------------------------------------------------------------- summaries
@dataclass(frozen=True)
class EpisodeSummary:
    """Summary of a set of episodes of one policy or controller (the keys of ``chladni simulate --json``).

    Plays are counted over the successful episodes only; where none arrived they are NaN (``null`` in JSON).

    Attributes
    ----------
    rollouts : int
        Episodes.
    success_rate, lost_rate, timeout_rate : float
        Fractions of the episodes that arrived, lost a particle off the plate, or reached the play limit.
    median_plays, plays_q25, plays_q75, mean_plays : float
        Plays to the target of the successful episodes: median, quartiles and mean (NaN when none arrived).
    return_60, return_60_std : float
        Mean and std over episodes of the summed reward of the first 60 plays, mm.
    max_plays : int
        The play limit of the episodes.
    """

    rollouts: int
    success_rate: float
    lost_rate: float
    timeout_rate: float
    median_plays: float
    plays_q25: float
    plays_q75: float
    mean_plays: float
    return_60: float
    return_60_std: float
    max_plays: int

    def as_dict(self) -> dict[str, Any]:
        """The summary as a dict (field order)."""
        return asdict(self)


def summarise(success: Any, lost: Any, plays: Any, return_60_mm: Any, max_plays: int) -> EpisodeSummary:
    """The :class:`EpisodeSummary` of episodes given per episode (arrays of length n).

    Parameters
    ----------
    success, lost : bool arrays (n,)
        Whether each episode arrived, and whether it lost a particle.
    plays : int array (n,)
        Plays made in each episode.
    return_60_mm : array (n,)
        Summed reward of each episode's first 60 plays, mm.
    max_plays : int
        The play limit the episodes ran under.
    """
    success = np.asarray(success, dtype=bool)
    lost = np.asarray(lost, dtype=bool)
    returns = np.asarray(return_60_mm, dtype=float)
    ok = np.asarray(plays)[success]
    q25, q50, q75 = (float(v) for v in np.percentile(ok, [25, 50, 75])) if ok.size else (math.nan,) * 3
    return EpisodeSummary(
        rollouts=int(success.size), success_rate=float(success.mean()), lost_rate=float(lost.mean()),
        timeout_rate=float((~success & ~lost).mean()), median_plays=q50, plays_q25=q25, plays_q75=q75,
        mean_plays=float(ok.mean()) if ok.size else math.nan, return_60=float(returns.mean()),
        return_60_std=float(returns.std()), max_plays=int(max_plays))
