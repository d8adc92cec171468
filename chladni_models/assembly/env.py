"""Gymnasium environment of the assembly task: many particles into a shape, one note per step.

Registered as ``"chladni/ShapeAssembly-v0"`` when this module is imported (``import chladni_models`` does)::

    import gymnasium
    import chladni_models  # noqa: F401  (registers the ids)

    env = gymnasium.make("chladni/ShapeAssembly-v0", model="plate.parquet", shape="letter_l", n_particles=25)

Observation: the particle positions, ``Box((P, 2), float32)`` in mm (x right, y down, clipped to the plate).
Action: a note, ``Discrete(n_notes)``. Reward: the decrease of the aligned cost in this play (mm^2; the cost is
the sum of squared distances of the particles to their targets after optimal assignment, rotation and
translation, :func:`.alignment.best_placement`). ``terminated`` when the RMS distance falls to ``goal_rms_mm``
(``info["success"]``) or a particle leaves the plate (``info["failure"]``; it keeps its last position on the
plate); ``truncated`` by the registration's ``max_episode_steps`` (1,500 plays, the issue's budget).

All randomness (the start draw over the inner 80 % of the plate, the plate's noise) comes from the generator
seeded by ``reset(seed=...)``; the target points are fixed by the constructor.
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces

from chladni_models.assembly.alignment import best_placement
from chladni_models.assembly.run import DEFAULT_SIZE_MM, uniform_start
from chladni_models.assembly.shapes import target_points
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.simulator import Simulator

__all__ = ["ASSEMBLY_ENV_ID", "ASSEMBLY_MAX_PLAYS", "ShapeAssemblyEnv"]

#: Id under which :class:`ShapeAssemblyEnv` is registered with Gymnasium.
ASSEMBLY_ENV_ID = "chladni/ShapeAssembly-v0"
#: Plays per episode of the registration (issue 15: at most 1,500 plays).
ASSEMBLY_MAX_PLAYS = 1500


class ShapeAssemblyEnv(gymnasium.Env):
    """Assemble ``n_particles`` particles into a shape on a simulated plate by playing one note per step.

    Parameters
    ----------
    model : PlateModel or path
        The plate model simulated.
    shape : str, path or array
        The shape (anything :func:`.shapes.target_points` takes; default the letter L).
    n_particles : int
        Particles (>= 2).
    size_mm : float
        Larger side of the shape, mm.
    goal_rms_mm : float
        RMS distance to the aligned targets at which an episode ends in success, mm.
    noise : {"gaussian", "none", "residuals"}
        The simulator's noise.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, model: PlateModel | str | os.PathLike[str], shape: Any = "letter_l", n_particles: int = 25,
                 size_mm: float = DEFAULT_SIZE_MM, goal_rms_mm: float = 1.0, noise: str = "gaussian",
                 render_mode: str | None = None) -> None:
        super().__init__()
        if render_mode is not None:
            raise ValueError("ShapeAssemblyEnv does not render")
        if int(n_particles) < 2:
            raise ValueError(f"n_particles must be at least 2, got {n_particles}")
        if not goal_rms_mm >= 0:
            raise ValueError(f"goal_rms_mm must be a non-negative distance, got {goal_rms_mm}")
        self.simulator = Simulator(model, seed=None, noise=noise)
        self.plate_size_mm = tuple(float(v) for v in self.simulator.plate_size_mm)
        self.n_particles = int(n_particles)
        self.targets_mm = target_points(shape, self.n_particles, size_mm, 0)
        self.goal_rms_mm = float(goal_rms_mm)
        high = np.broadcast_to(np.array(self.plate_size_mm, dtype=np.float32), (self.n_particles, 2)).copy()
        self.observation_space = spaces.Box(low=np.zeros_like(high), high=high, dtype=np.float32)
        self.action_space = spaces.Discrete(self.simulator.n_notes)
        self._xy: np.ndarray | None = None
        self._assignment: np.ndarray | None = None
        self._cost = float("nan")
        self._plays = 0

    def _observation(self) -> np.ndarray:
        assert self._xy is not None
        return np.clip(self._xy, 0.0, self.plate_size_mm).astype(np.float32)

    def _measure(self) -> float:
        placement = best_placement(self._xy, self.targets_mm, self._assignment)
        self._assignment = placement.assignment
        return placement.cost_mm2

    def _info(self, off: np.ndarray) -> dict[str, Any]:
        rms = float(np.sqrt(self._cost / self.n_particles))
        return {"cost_mm2": self._cost, "rms_mm": rms, "success": bool(rms <= self.goal_rms_mm),
                "failure": bool(off.any()), "off_plate": off.copy(), "positions_mm": self._xy.copy(),
                "plays": self._plays}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode from positions drawn uniformly over the inner 80 % of the plate."""
        super().reset(seed=seed)
        self.simulator.rng = self.np_random  # the plate's noise from the episode's one generator
        self._xy = uniform_start(self.n_particles, self.plate_size_mm, self.np_random)
        self._assignment = None
        self._cost = self._measure()
        self._plays = 0
        return self._observation(), self._info(np.zeros(self.n_particles, dtype=bool))

    def _ready(self) -> np.ndarray:
        if self._xy is None:
            raise RuntimeError("call reset() before step()")
        return self._xy

    def _note(self, action: Any) -> int:
        if self.action_space.contains(action):
            return int(action)
        raise ValueError(f"action must be a note index 0-{self.action_space.n - 1}, got {action!r}")

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Play note ``action``; the reward is the decrease of the aligned cost, mm^2."""
        new, off = self.simulator.step(self._ready(), self._note(action))
        new = np.asarray(new, dtype=float)
        off = np.asarray(off, dtype=bool) | ~np.isfinite(new).all(1)
        # A particle off the plate (or in a cell without data) keeps its last position: the cost stays finite.
        self._xy = np.where(off[:, None], self._xy, new)
        before = self._cost
        self._cost = self._measure()
        self._plays += 1
        info = self._info(off)
        return self._observation(), float(before - self._cost), info["success"] or info["failure"], False, info


if ASSEMBLY_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ASSEMBLY_ENV_ID, entry_point=f"{__name__}:ShapeAssemblyEnv",
                       max_episode_steps=ASSEMBLY_MAX_PLAYS)
