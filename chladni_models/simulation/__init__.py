"""Stage 3: the stochastic simulator, the Gymnasium environment and the model-based controllers.

:mod:`.simulator` (one play's transitions drawn from a plate model), :mod:`.env` (the environment
that a model-free learner sees, and the :class:`Rig` seam), :mod:`.controllers` (random and greedy),
:mod:`.dp` (the DP optimum) and :mod:`.rollout` (batched rollouts of a controller).
"""

from __future__ import annotations

from .controllers import CONTROLLERS, Controller, GreedyController, RandomController, make_controller
from .dp import DP_BYTES_PER_TRANSITION, DP_GRID, DP_MAX_BYTES, DPController
from .env import ENV_ID, PlateEnv, PlateVectorEnv, Rig, SimulatedRig
from .rollout import ROLLOUT_MAX_BYTES, RolloutResult, check_rollout_memory, rollout
from .simulator import MAX_TABLE_BYTES, NOISE_MODES, Simulator, load_model

__all__ = [
    "CONTROLLERS",
    "DP_BYTES_PER_TRANSITION",
    "DP_GRID",
    "DP_MAX_BYTES",
    "ENV_ID",
    "MAX_TABLE_BYTES",
    "NOISE_MODES",
    "ROLLOUT_MAX_BYTES",
    "Controller",
    "DPController",
    "GreedyController",
    "PlateEnv",
    "PlateVectorEnv",
    "RandomController",
    "Rig",
    "RolloutResult",
    "SimulatedRig",
    "Simulator",
    "check_rollout_memory",
    "load_model",
    "make_controller",
    "rollout",
]
