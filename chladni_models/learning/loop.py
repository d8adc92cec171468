"""The interaction loop: episodes played in a Gymnasium environment, greedy evaluations, and :func:`train`.

Only ``env.reset``, ``env.step``, ``env.observation_space`` and ``env.action_space`` are used: the learners
see observations (particle positions, mm), rewards and episode ends, never the plate. The episode rules
(arrival, the play limits, the 60-play return, the summary of a set of episodes) are those of
:mod:`chladni_models.task`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from ..task import (
    EVAL_MAX_PLAYS,
    RETURN_PLAYS,
    TRAIN_MAX_PLAYS,
    EpisodeSummary,
    Task,
    keep_last_known,
    reached,
    summarise,
)
from .base import EpisodeRecord, Learner, Transitions, probe_states

__all__ = ["EvaluationResult", "TrainingResult", "evaluate", "run_episode", "train"]

logger = logging.getLogger(__name__)


def run_episode(env: Any, policy: Callable[[np.ndarray], int], task: Task, max_plays: int,
            seed: int | None = None) -> tuple[Transitions, bool]:
    """Play one episode of at most ``max_plays`` notes chosen by ``policy(xy_mm)`` (positions (P, 2) mm).

    The environment's own play limit (Gymnasium's ``TimeLimit``) is respected; ``max_plays`` adds one of ours.
    A particle the environment reports no position for keeps its last known one.

    Parameters
    ----------
    env : gymnasium.Env
    policy : callable
        Positions (P, 2) mm -> note index.
    task : Task
    max_plays : int
        Plays at most.
    seed : int, optional
        Seed of ``env.reset``.

    Returns
    -------
    batch : Transitions
        The episode's plays (goal = the task's target). ``truncated`` marks a play limit that ended the episode
        without it terminating (a last play that also terminated is ``terminal`` only).
    success : bool
        Whether the episode ended with every particle within tolerance of its target.
    """
    obs, _ = env.reset(seed=seed)
    p = task.n_particles
    goal = np.asarray(task.target_mm, float).reshape(p, 2)
    xy = np.asarray(obs, dtype=float).reshape(p, 2)
    rows: list[tuple] = []
    success = False
    for t in range(max_plays):
        action = int(policy(xy))
        obs, reward, terminated, truncated, _info = env.step(action)
        nxt = keep_last_known(xy, np.asarray(obs, dtype=float).reshape(p, 2))
        terminated = bool(terminated)
        success = terminated and bool(reached(nxt, goal, task.tolerance_mm))
        ended_by_limit = (bool(truncated) or t + 1 == max_plays) and not terminated
        rows.append((xy, action, float(reward), nxt, terminated, ended_by_limit))
        xy = nxt
        if terminated or truncated:
            break
    n = len(rows)
    batch = Transitions(np.array([r[0] for r in rows]).reshape(n, p, 2), np.array([r[1] for r in rows], np.int64),
                        np.array([r[2] for r in rows], float), np.array([r[3] for r in rows]).reshape(n, p, 2),
                        np.array([r[4] for r in rows], bool), np.array([r[5] for r in rows], bool),
                        np.broadcast_to(goal, (n, p, 2)).copy())
    return batch, success


class EvaluationResult(NamedTuple):
    """Rollouts of one policy, per rollout (arrays (n_rollouts,)).

    Attributes
    ----------
    success : bool array
        Whether the rollout arrived.
    plays : int array
        Plays until the end of the rollout.
    return_60 : array
        Summed reward of the first 60 plays (:data:`~chladni_models.task.RETURN_PLAYS`), mm.
    off_plate : bool array
        Whether the rollout ended with a particle lost.
    max_plays : int
        The play limit of the rollouts.
    """

    success: np.ndarray
    plays: np.ndarray
    return_60: np.ndarray
    off_plate: np.ndarray
    max_plays: int

    def summary(self) -> EpisodeSummary:
        """The summary of the rollouts (:func:`chladni_models.task.summarise`)."""
        return summarise(self.success, self.off_plate, self.plays, self.return_60, self.max_plays)


def evaluate(env: Any, policy: Callable[[np.ndarray], int], task: Task, rollouts: int, max_plays: int,
             seed: int) -> EvaluationResult:
    """``rollouts`` episodes of ``policy`` from reset seeds ``seed, seed + 1, ...``, at most ``max_plays`` plays
    each: the per-rollout results."""
    success = np.zeros(rollouts, bool)
    plays = np.zeros(rollouts, np.int64)
    ret60 = np.zeros(rollouts)
    off = np.zeros(rollouts, bool)
    for i in range(rollouts):
        batch, ok = run_episode(env, policy, task, max_plays, seed=seed + i)
        success[i], plays[i] = ok, len(batch)
        ret60[i] = batch.reward[:RETURN_PLAYS].sum()
        off[i] = bool(batch.terminal[-1]) and not ok if len(batch) else False
    return EvaluationResult(success, plays, ret60, off, int(max_plays))


@dataclass
class TrainingResult:
    """What :func:`train` returns.

    Attributes
    ----------
    learner : Learner
        The trained learner; its greedy policy is ``learner.act(xy, explore=False)``.
    log : list of EpisodeRecord
        One record per episode.
    checkpoints : dict
        Episode -> summary of the greedy-evaluation rollouts after it.
    q_snapshots : dict
        Episode -> copy of the learner's weights after it (``snapshot_episodes``).
    """

    learner: Learner
    log: list[EpisodeRecord] = field(default_factory=list)
    checkpoints: dict[int, EpisodeSummary] = field(default_factory=dict)
    q_snapshots: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)


def train(env: Any, task: Task, config: Any, episodes: int, seed: int, max_plays: int = TRAIN_MAX_PLAYS,
          eval_env: Any = None, eval_every: int = 5, eval_rollouts: int = 10, eval_max_plays: int = EVAL_MAX_PLAYS,
          snapshot_episodes: tuple[int, ...] = (), progress: bool = False) -> TrainingResult:
    """Learn a policy from ``episodes`` episodes of interaction with ``env``.

    Parameters
    ----------
    env : gymnasium.Env
        The training environment (e.g. ``start_mode="box"``). Only ``reset``, ``step`` and the spaces are used.
    task : Task
        Targets, tolerance and plate size (see :meth:`Task.from_env`).
    config : RBFConfig, MLPConfig or PaperConfig
        The algorithm (by the configuration's type, see :data:`~chladni_models.learning.ALGORITHMS`) and its
        hyper-parameters.
    episodes : int
    seed : int
        Seeds the learner and the environment (first ``reset``).
    max_plays : int
        Plays per training episode at most (the environment's own limit applies too).
    eval_env : gymnasium.Env, optional
        Environment of the greedy-evaluation rollouts (e.g. the fixed start); none when omitted.
    eval_every, eval_rollouts, eval_max_plays : int
        Evaluate the greedy policy every ``eval_every`` episodes (and after the last one), ``eval_rollouts``
        rollouts of at most ``eval_max_plays`` plays.
    snapshot_episodes : tuple of int
        Episodes after which a copy of the weights is kept (for the report's Q maps).
    progress : bool
        Show a tqdm progress bar on stderr.
    """
    from tqdm import tqdm

    from . import make_learner  # the registry imports this module

    n_notes = int(env.action_space.n)
    learner = make_learner(task, n_notes, config, seed)
    result = TrainingResult(learner)
    probes = probe_states(task)
    q_before = learner.q_values(probes)
    env_seed = int(np.random.default_rng(seed).integers(2**31))
    bar = tqdm(range(1, episodes + 1), desc=f"train {learner.algo}", disable=None if progress else True,
               unit="episode")
    for episode in bar:
        eps = learner.exploration()
        batch, success = run_episode(env, lambda xy: learner.act(xy, explore=True), task, max_plays,
                                 seed=env_seed if episode == 1 else None)
        learner.add_episode(batch)
        q_after = learner.q_values(probes)
        delta_q = float(np.sqrt(np.mean((q_after - q_before) ** 2)))
        q_before = q_after
        result.log.append(EpisodeRecord(episode, float(batch.reward.sum()), len(batch), success,
                                        len(learner.data), delta_q, eps))
        if episode in snapshot_episodes:
            result.q_snapshots[episode] = learner.state_dict()
        if eval_env is not None and (episode % eval_every == 0 or episode == episodes):
            ev = evaluate(eval_env, lambda xy: learner.act(xy, explore=False), task, eval_rollouts,
                          eval_max_plays, seed=seed * 1000 + 7)
            result.checkpoints[episode] = ev.summary()
            bar.set_postfix(success=f"{result.checkpoints[episode].success_rate:.2f}")
            logger.debug("episode %d: greedy success %.2f", episode, result.checkpoints[episode].success_rate)
    return result
