"""Evaluation of a training run: the learnt policy's greedy rollouts beside the model-based reference controllers.

:func:`evaluate_run` rolls the policy saved in a run folder (``chladni train``) out on a simulation of a plate
model, through the Gymnasium environment (the learner again sees only the environment), and the random, greedy
and DP controllers (which know the model) on the same task, each from the task's start. The result
(:class:`RunEvaluation`) is what ``chladni evaluate`` prints and writes as JSON and what the report shows.
Deterministic for a seed.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .controllers import CONTROLLERS, make_controller, rollout
from .errors import InputError
from .plate_model import PlateModel
from .simulator import Simulator, load_model
from .task import EVAL_MAX_PLAYS, EpisodeSummary

__all__ = ["BASELINES", "RunEvaluation", "evaluate_run"]

logger = logging.getLogger(__name__)

#: Reference controllers evaluated by default.
BASELINES = CONTROLLERS


@dataclass(frozen=True)
class RunEvaluation:
    """The evaluation of a training run.

    Attributes
    ----------
    algo : str
        The run's algorithm; ``episodes`` its training episodes, ``train_seed`` its training seed.
    start_mm, target_mm : array (P, 2)
        The task's start and targets, mm; ``tolerance_mm`` its arrival radius.
    max_plays : int
        Plays per rollout at most; ``seed`` the evaluation seed.
    policy : EpisodeSummary
        The learnt policy's rollouts.
    baselines : dict of str to EpisodeSummary
        Each reference controller's rollouts (DP only for one particle).
    """

    algo: str
    episodes: int
    train_seed: int
    start_mm: np.ndarray
    target_mm: np.ndarray
    tolerance_mm: float
    max_plays: int
    seed: int
    policy: EpisodeSummary
    baselines: dict[str, EpisodeSummary] = field(default_factory=dict)

    @property
    def median_plays_over_dp(self) -> float:
        """The policy's median plays over the DP controller's (NaN without a DP baseline or an arrival)."""
        dp = self.baselines.get("dp")
        if dp is None or not (math.isfinite(dp.median_plays) and dp.median_plays > 0):
            return math.nan
        return self.policy.median_plays / dp.median_plays

    def as_dict(self) -> dict[str, Any]:
        """The JSON document of ``chladni evaluate``: the task and the policy's summary at the top level, the
        controllers' summaries under ``baselines``, and ``median_plays_over_dp`` when it is defined."""
        out: dict[str, Any] = {"algo": self.algo, "episodes": self.episodes, "train_seed": self.train_seed,
                               "start_mm": np.asarray(self.start_mm).tolist(),
                               "target_mm": np.asarray(self.target_mm).tolist(), "tolerance_mm": self.tolerance_mm,
                               "max_plays": self.max_plays, "seed": self.seed, **self.policy.as_dict(),
                               "baselines": {k: v.as_dict() for k, v in self.baselines.items()}}
        ratio = self.median_plays_over_dp
        if math.isfinite(ratio):
            out["median_plays_over_dp"] = ratio
        return out


def evaluate_run(run_dir: str | os.PathLike[str], model: PlateModel | str | os.PathLike[str], *,
                 rollouts: int = 100, max_plays: int = EVAL_MAX_PLAYS, seed: int = 0,
                 baselines: Sequence[str] = BASELINES, dp_grid: int | None = None,
                 progress: bool = False) -> RunEvaluation:
    """Evaluate the policy in ``run_dir`` and the reference ``baselines`` on a simulation of ``model``.

    Parameters
    ----------
    run_dir : path-like
        Output folder of ``chladni train`` (``policy.json`` + ``policy.pt``).
    model : PlateModel or path
        The plate model to simulate (and that the controllers know).
    rollouts : int
        Rollouts per policy and controller, each from the task's start.
    max_plays : int
        Plays per rollout at most.
    seed : int
        Seeds the policy's rollouts (reset seeds ``seed, seed+1, ...``) and each controller's own streams.
    baselines : sequence of {"random", "greedy", "dp"}
        Reference controllers; ``"dp"`` is skipped (with a warning) for several particles.
    dp_grid : int, optional
        DP lattice nodes per axis (default: :class:`~chladni_models.controllers.DPController`'s).
    progress : bool
        Progress bars on stderr (TTY only).

    Raises
    ------
    InputError
        An unreadable run folder or plate model, or a model whose notes differ from the policy's.
    """
    import gymnasium
    import torch

    from . import envs  # noqa: F401  (registers the environment)
    from .learning import evaluate
    from .policy import load_policy

    if rollouts < 1 or max_plays < 1:
        raise ValueError(f"rollouts and max_plays must be at least 1, got {rollouts} and {max_plays}")
    unknown = [b for b in baselines if b not in CONTROLLERS]
    if unknown:
        raise ValueError(f"unknown controller(s) {', '.join(unknown)}; choose from {', '.join(CONTROLLERS)}")
    torch.set_num_threads(1)
    learner, doc = load_policy(run_dir)
    plate = load_model(model)
    env_doc = doc["env"]
    start = np.asarray(env_doc["start"], float)
    target = np.asarray(env_doc["target"], float)
    tolerance = float(env_doc["tolerance_mm"])
    if plate.n_notes != learner.n_notes:
        raise InputError(None if isinstance(model, PlateModel) else model,
                         f"has {plate.n_notes} notes but the policy plays {learner.n_notes}")
    env = gymnasium.make("chladni/PlateManipulation-v0", model=plate, start=start.tolist(), target=target.tolist(),
                         tolerance_mm=tolerance, start_mode="fixed", max_episode_steps=max_plays)
    policy = evaluate(env, lambda xy: learner.act(xy, explore=False), learner.task, rollouts, max_plays, seed)
    summaries: dict[str, EpisodeSummary] = {}
    for k, name in enumerate(baselines):
        if name == "dp" and len(target) != 1:
            logger.warning("dp moves one particle: skipped for %d particles", len(target))
            continue
        options = {"grid": dp_grid} if name == "dp" and dp_grid is not None else {}
        controller = make_controller(name, plate, target, tolerance_mm=tolerance, **options)
        sim_seed, ctrl_seed = np.random.SeedSequence([seed, k]).spawn(2)
        simulator = Simulator(plate, seed=np.random.default_rng(sim_seed))
        res = rollout(simulator, controller, np.broadcast_to(start, (rollouts, *start.shape)).copy(), target,
                      tolerance, max_plays, rng=np.random.default_rng(ctrl_seed), progress=progress)
        summaries[name] = res.summary()
    return RunEvaluation(algo=doc["algo"], episodes=doc["episodes"], train_seed=doc["seed"], start_mm=start,
                         target_mm=target, tolerance_mm=tolerance, max_plays=max_plays, seed=seed,
                         policy=policy.summary(), baselines=summaries)
