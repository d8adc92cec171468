"""Gymnasium environment for moving particles on a Chladni plate to targets by playing notes.

Importing this module registers the environment as ``"chladni/PlateManipulation-v0"``::

    import gymnasium
    import chladni_models.simulation.env  # noqa: F401  (registers the id)

    env = gymnasium.make("chladni/PlateManipulation-v0", model="plate.parquet", start=[(10, 10)],
                         target=[(40, 10)], tolerance_mm=1.5, start_mode="fixed", max_episode_steps=300)

(``gymnasium.make("chladni_models.simulation.env:chladni/PlateManipulation-v0", ...)`` imports it on the fly.) As for
Gymnasium's own environments, the play limit belongs to the registration: ``max_episode_steps`` (default
:data:`chladni_models.core.task.TRAIN_MAX_PLAYS`, the paper's 110 plays) wraps the environment in ``TimeLimit``;
a :class:`PlateEnv` built directly has no limit. The episode rules (reward, arrival, loss, start draws) are
those of :mod:`chladni_models.core.task`.

The environment sees the plate only through a :class:`Rig`: positions in, note out. :class:`SimulatedRig`
implements it with a :class:`chladni_models.simulation.simulator.Simulator`; a driver of the real plate (play a note,
track the particles with the camera) can implement the same three members and be passed as ``rig=``.

:class:`PlateVectorEnv` is the registration's ``vector_entry_point``: ``gymnasium.make_vec(ENV_ID, num_envs=N,
vectorization_mode="vector_entry_point", ...)`` simulates N episodes with one simulator call per play, each
episode the numbers of a :class:`PlateEnv` reset with the same seed (the greedy evaluations of training run
their rollouts on it).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import replace
from typing import Any, ClassVar, Protocol, runtime_checkable

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv

from chladni_models.core.task import (
    START_MODES,
    TOLERANCE_MM,
    TRAIN_MAX_PLAYS,
    Task,
    as_positions,
    distance_to_target,
    draw_starts,
    episode_end,
    play_outcome,
)
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.simulator import Simulator

__all__ = ["ENV_ID", "PlateEnv", "PlateVectorEnv", "Rig", "SimulatedRig"]

logger = logging.getLogger(__name__)

#: Id under which :class:`PlateEnv` is registered with Gymnasium.
ENV_ID = "chladni/PlateManipulation-v0"


@runtime_checkable
class Rig(Protocol):
    """What the environment needs from a plate, simulated or real: positions in, note out.

    Attributes
    ----------
    n_notes : int
        Number of notes that can be played (the action space is ``Discrete(n_notes)``).
    plate_size_mm : (float, float)
        Plate width and height, mm.
    """

    n_notes: int
    plate_size_mm: tuple[float, float]

    def reset(self, xy_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Bring the particles to (or as near as possible to) ``xy_mm`` (P, 2) and return where they are.

        ``rng`` is the environment's random generator: a simulated rig draws all its randomness from it.
        """
        ...

    def play(self, note: int) -> tuple[np.ndarray, np.ndarray]:
        """Play ``note`` once; return the particle positions after it (P, 2) in mm and off-plate flags (P,)."""
        ...


class SimulatedRig:
    """A :class:`Rig` backed by a :class:`Simulator` (the particles are placed exactly where asked).

    Parameters
    ----------
    simulator : Simulator
        The transition model; its random stream is replaced by the generator given to :meth:`reset`.
    """

    def __init__(self, simulator: Simulator) -> None:
        self.simulator = simulator
        self.n_notes = simulator.n_notes
        self.plate_size_mm = simulator.plate_size_mm
        self._xy: np.ndarray | None = None

    def reset(self, xy_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Place the particles at ``xy_mm`` (P, 2); the simulator then draws from ``rng``."""
        self.simulator.rng = rng
        self._xy = np.array(xy_mm, dtype=float).reshape(-1, 2)
        return self._xy.copy()

    def play(self, note: int) -> tuple[np.ndarray, np.ndarray]:
        """One simulated play of ``note``; positions (P, 2) mm and off-plate flags (P,)."""
        if self._xy is None:
            raise RuntimeError("reset the rig before playing")
        new, off = self.simulator.step(self._xy, int(note))
        self._xy = new.astype(float)
        return self._xy.copy(), off


class PlateEnv(gymnasium.Env):
    """Move ``P`` particles on a Chladni plate to their targets by playing one note per step.

    Each step plays one note on the plate, which moves every particle (mean displacement of that note at
    the particle's position plus noise, as recorded in the plate model, or the real plate's response).

    Action space
    ------------
    ``Discrete(n_notes)``: the 0-based index of the note to play (52 notes C6..D#10 for the lab's plates).

    Observation space
    -----------------
    ``Box(low=0, high=(W, H), shape=(P, 2), dtype=float32)``: the particle positions in mm, origin at the
    plate's top-left corner, x right, y down, row ``p`` for particle ``p``. Positions are clipped to the plate;
    ``info["positions_mm"]`` has the unclipped values (float64).

    Rewards
    -------
    The lab's paper (Eq. 7-8): per particle, the signed length of the projection of its displacement in this
    step onto the unit vector from its position before the step to its target, summed over the particles:

    .. math:: r_t = \\sum_p (x_{p,t+1} - x_{p,t}) \\cdot \\frac{g_p - x_{p,t}}{\\lVert g_p - x_{p,t} \\rVert}

    in mm (positive when the particles move towards their targets). A particle exactly on its target
    contributes 0. There is no bonus for success and no penalty for leaving the plate. A particle lost in a
    cell the plate model has no data for (NaN fields) keeps its last position and contributes 0 to that step.

    Episode end
    -----------
    ``terminated`` when, after a step, every particle is within ``tolerance_mm`` of its target
    (``info["success"]`` True) or any particle has left the plate (``info["failure"]`` True,
    ``info["off_plate"]`` says which). ``truncated`` (by Gymnasium's ``TimeLimit``) after ``max_episode_steps``
    plays, given to ``gymnasium.make`` (default 110). ``info`` also holds ``distance_mm`` (P,),
    ``positions_mm`` (P, 2) and ``plays``.

    Arguments
    ---------
    model : PlateModel or path, optional
        Plate model (or its Parquet file) to simulate; needed unless ``rig`` is given.
    start : list of (x, y), optional
        Start position of each particle, mm. Needed for ``start_mode`` ``"fixed"`` and ``"box"``.
    target : list of (x, y)
        Target of each particle, mm (sets the number of particles ``P``).
    tolerance_mm : float
        Distance to its target within which a particle counts as arrived, mm (default 1.5).
    start_mode : {"fixed", "box", "uniform"}
        ``"fixed"``: every episode starts at ``start``. ``"box"``: each particle's start is drawn uniformly
        in the axis-aligned box spanned by its ``start`` and its target (the paper's training protocol).
        ``"uniform"``: uniformly over the plate. Draws with every particle already within tolerance are
        redrawn.
    rig : Rig, optional
        The plate to act on instead of a simulation of ``model`` (e.g. a driver of the real rig).
    noise : {"gaussian", "none", "residuals"}
        Noise model of the simulation (see :class:`chladni_models.simulation.simulator.Simulator`).

    Notes
    -----
    All randomness (start draws and the simulator's noise) comes from the generator seeded by
    ``reset(seed=...)``. ``reset(options={"start": [(x, y), ...]})`` starts one episode at given positions.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, model: PlateModel | str | os.PathLike[str] | None = None,
                 start: Sequence[Sequence[float]] | None = None,
                 target: Sequence[Sequence[float]] | None = None, tolerance_mm: float = TOLERANCE_MM,
                 start_mode: str = "fixed", rig: Rig | None = None,
                 noise: str = "gaussian", render_mode: str | None = None) -> None:
        super().__init__()
        if render_mode is not None:
            raise ValueError("PlateEnv does not render")
        if rig is None:
            if model is None:
                raise ValueError("PlateEnv needs a plate model (model=) or a rig (rig=)")
            rig = SimulatedRig(Simulator(model, seed=None, noise=noise))
        elif model is not None:
            raise ValueError("give either model= or rig=, not both")
        if not isinstance(rig, Rig):
            raise TypeError("rig must implement reset(xy_mm, rng) and play(note), with n_notes and plate_size_mm")
        if target is None:
            raise ValueError("PlateEnv needs target=[(x, y), ...] in mm")
        if start_mode not in START_MODES:
            raise ValueError(f"start_mode must be one of {', '.join(START_MODES)}, got {start_mode!r}")
        self.rig = rig
        self.plate_size_mm = tuple(float(v) for v in rig.plate_size_mm)
        if start is None and start_mode != "uniform":
            raise ValueError(f"start_mode={start_mode!r} needs start=[(x, y), ...]")
        self.task = Task(as_positions(target, "target"), float(tolerance_mm), self.plate_size_mm,
                         None if start is None else as_positions(start, "start")).check()
        self.target_mm = self.task.target_mm
        self.start_mm = self.task.start_mm
        n = self.task.n_particles
        width, height = self.plate_size_mm
        self.tolerance_mm = self.task.tolerance_mm
        self.start_mode = start_mode
        self.n_particles = n
        high = np.broadcast_to(np.array([width, height], dtype=np.float32), (n, 2)).copy()
        self.observation_space = spaces.Box(low=np.zeros((n, 2), np.float32), high=high, dtype=np.float32)
        self.action_space = spaces.Discrete(int(rig.n_notes))
        self._size = np.array(self.plate_size_mm, dtype=float)
        self._xy: np.ndarray | None = None
        self._plays = 0

    # ------------------------------------------------------------------ gymnasium API
    def _observation(self) -> np.ndarray:
        assert self._xy is not None
        # np.clip's numbers (NaN stays NaN) in two calls instead of its Python wrapper's dozen: once a play.
        return np.minimum(np.maximum(self._xy, 0.0), self._size).astype(np.float32)

    def _info(self, off: np.ndarray, ended: tuple[Any, Any] | None = None) -> dict[str, Any]:
        assert self._xy is not None
        arrived, lost = episode_end(self._xy, off, self.target_mm, self.tolerance_mm) if ended is None else ended
        return {"success": bool(arrived), "failure": bool(lost), "off_plate": off.copy(),
                "distance_mm": distance_to_target(self._xy, self.target_mm),
                "positions_mm": self._xy.copy(), "plays": self._plays}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``options={"start": [(x, y), ...]}`` overrides the start positions once.

        Raises
        ------
        ValueError
            For a start in ``options`` that the constructor would refuse (off the plate, the wrong number of
            positions, not finite).
        """
        super().reset(seed=seed)
        if options and options.get("start") is not None:
            xy = as_positions(options["start"], "options['start']")
            if xy.shape != self.target_mm.shape:
                raise ValueError(f"options['start'] needs {self.n_particles} positions")
            try:
                # The constructor's rules: a start off the plate is refused, not clipped into the observation.
                replace(self.task, start_mm=xy).check()
            except ValueError as exc:
                raise ValueError(f"options['start']: {exc}") from None
        else:
            xy = draw_starts(self.np_random, self.start_mode, self.start_mm, self.target_mm, self.tolerance_mm,
                             self.plate_size_mm)
        self._xy = np.asarray(self.rig.reset(xy, self.np_random), dtype=float).reshape(-1, 2)
        self._plays = 0
        return self._observation(), self._info(np.zeros(self.n_particles, dtype=bool))

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Play note ``action``; returns ``(observation, reward, terminated, truncated, info)``."""
        if self._xy is None:
            raise RuntimeError("call reset() before step()")
        # Gymnasium's Discrete.contains, without its per-call numpy type lookups for a plain note index.
        fast = isinstance(action, (int, np.integer)) and not isinstance(action, (bool, np.bool_))
        if not (0 <= action < self.action_space.n if fast else self.action_space.contains(action)):
            raise ValueError(f"action must be a note index 0-{self.action_space.n - 1}, got {action!r}")
        before = self._xy
        after, off = self.rig.play(int(action))
        off = np.asarray(off, dtype=bool).reshape(-1)
        # A particle without a position keeps its last one: observations stay in the space, the reward finite.
        self._xy, reward, arrived, lost = play_outcome(before, np.asarray(after, dtype=float).reshape(-1, 2), off,
                                                       self.target_mm, self.tolerance_mm)
        self._plays += 1
        info = self._info(off, (arrived, lost))
        terminated = info["success"] or info["failure"]
        return self._observation(), float(reward), terminated, False, info


class PlateVectorEnv(VectorEnv):
    """``num_envs`` simulated episodes of :class:`PlateEnv` played at once: one simulator call per play.

    Copy ``i`` is the episode a ``gymnasium.make(ENV_ID, ...)`` environment plays when reset with seed
    ``seed + i`` (``reset(seed=seed)``, or ``reset(seed=[s0, s1, ...])``) and given the same notes: the same
    observations, rewards, ends and positions, bit for bit, since each copy draws its start and its noise from
    its own generator (:meth:`Simulator.step` with ``rngs``). Gymnasium's vector API, without autoreset
    (``metadata["autoreset_mode"]`` is ``DISABLED``): a copy whose episode has ended stays where it is (its note
    is not played, its reward is 0, its ``terminated`` / ``truncated`` stay True) until it is reset, e.g.
    ``reset(options={"reset_mask": mask})``.

    Arguments
    ---------
    num_envs : int
        Number of episodes played at once (>= 1).
    model, start, target, tolerance_mm, start_mode, noise
        As for :class:`PlateEnv` (simulations only: no ``rig``).
    max_episode_steps : int, optional
        Play limit of every episode (``truncated`` at it, as ``TimeLimit`` does); none when omitted.

    Notes
    -----
    ``info`` holds per copy (first axis): ``success``, ``failure`` (bool), ``off_plate`` (P,), ``distance_mm``
    (P,), ``positions_mm`` (P, 2) and ``plays``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "autoreset_mode": AutoresetMode.DISABLED}

    def __init__(self, num_envs: int, model: PlateModel | str | os.PathLike[str] | None = None,
                 start: Sequence[Sequence[float]] | None = None,
                 target: Sequence[Sequence[float]] | None = None, tolerance_mm: float = TOLERANCE_MM,
                 start_mode: str = "fixed", noise: str = "gaussian", max_episode_steps: int | None = None,
                 render_mode: str | None = None) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if max_episode_steps is not None and int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be at least 1, got {max_episode_steps}")
        # One PlateEnv checks the arguments and holds the task, the spaces and the simulator.
        self._single = PlateEnv(model=model, start=start, target=target, tolerance_mm=tolerance_mm,
                                start_mode=start_mode, noise=noise, render_mode=render_mode)
        self.simulator: Simulator = self._single.rig.simulator
        self.num_envs = int(num_envs)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.single_observation_space = self._single.observation_space
        self.single_action_space = self._single.action_space
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.task = self._single.task
        self.n_particles = self._single.n_particles
        self.plate_size_mm = self._single.plate_size_mm
        self.render_mode = None
        n, p = self.num_envs, self.n_particles
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._xy = np.full((n, p, 2), np.nan)
        self._off = np.zeros((n, p), dtype=bool)
        self._plays = np.zeros(n, dtype=np.int64)
        self._terminated = np.ones(n, dtype=bool)   # no episode yet: nothing to play until a reset
        self._truncated = np.zeros(n, dtype=bool)
        self._started = False

    def _observation(self) -> np.ndarray:
        return np.minimum(np.maximum(self._xy, 0.0), self._single._size).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        arrived, lost = episode_end(self._xy, self._off, self.task.target_mm, self.task.tolerance_mm)
        return {"success": arrived, "failure": lost, "off_plate": self._off.copy(),
                "distance_mm": distance_to_target(self._xy, self.task.target_mm),
                "positions_mm": self._xy.copy(), "plays": self._plays.copy()}

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start the episodes of every copy, or of those in ``options["reset_mask"]`` (bool (num_envs,)).

        ``seed``: an int seeds copy ``i`` with ``seed + i``; a list gives each copy's seed (None: a copy keeps
        its generator, or gets a fresh one on its first reset).
        """
        n = self.num_envs
        mask = np.ones(n, dtype=bool)
        if options and options.get("reset_mask") is not None:
            mask = np.asarray(options["reset_mask"], dtype=bool).reshape(-1)
            if mask.shape != (n,):
                raise ValueError(f"options['reset_mask'] needs {n} values, got {mask.shape[0]}")
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"reset(seed=...) needs {n} seeds, got {len(seeds)}")
        for i in np.flatnonzero(mask):
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(seeds[i])   # what Env.reset(seed=...) does
            self._xy[i] = draw_starts(self._rngs[i], self._single.start_mode, self.task.start_mm,
                                      self.task.target_mm, self.task.tolerance_mm, self.plate_size_mm)
            self._off[i] = False
            self._plays[i] = 0
            self._terminated[i] = self._truncated[i] = False
        self._started = True
        return self._observation(), self._info()

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Play note ``actions[i]`` in every copy whose episode goes on; returns ``(observations, rewards,
        terminated, truncated, info)``, arrays with the copies on the first axis."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        notes = np.asarray(actions).reshape(-1)
        if notes.shape != (self.num_envs,) or not np.issubdtype(notes.dtype, np.integer):
            raise ValueError(f"actions must be {self.num_envs} note indices, got {actions!r}")
        live = ~(self._terminated | self._truncated)
        rewards = np.zeros(self.num_envs)
        idx = np.flatnonzero(live)
        if idx.size:
            if notes[idx].min() < 0 or notes[idx].max() >= self.single_action_space.n:
                raise ValueError(f"actions must be note indices 0-{self.single_action_space.n - 1}, got {notes}")
            before = self._xy[idx]
            after, off = self.simulator.step(before, notes[idx], rngs=[self._rngs[i] for i in idx])
            after, rewards[idx], arrived, lost = play_outcome(before, after.astype(float), off, self.task.target_mm,
                                                              self.task.tolerance_mm)
            self._xy[idx] = after
            self._off[idx] = off
            self._plays[idx] += 1
            self._terminated[idx] = arrived | lost
            if self.max_episode_steps is not None:
                self._truncated[idx] = self._plays[idx] >= self.max_episode_steps
        return self._observation(), rewards, self._terminated.copy(), self._truncated.copy(), self._info()


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:PlateEnv", max_episode_steps=TRAIN_MAX_PLAYS,
                       vector_entry_point=f"{__name__}:PlateVectorEnv")
