"""The interaction loop: episodes played in a Gymnasium environment, greedy evaluations, and :func:`train`.

Only ``env.reset``, ``env.step``, ``env.observation_space`` and ``env.action_space`` are used: the learners
see observations (particle positions, mm), rewards and episode ends, never the plate. The episode rules
(arrival, the play limits, the 60-play return, the summary of a set of episodes) are those of
:mod:`chladni_models.core.task`.

Checkpoints (:class:`TrainingState`, ``train(..., checkpoint_every=N, on_checkpoint=...)``) and resuming
(``train(..., resume=state)``) are bookkeeping of the loop, not something the learner sees: besides the
learner's and the loop's own state, a checkpoint holds the training environment's random state, read from and
restored to Gymnasium's ``env.np_random`` (its seeded generator, the only state of the environment that outlives
an episode; every episode starts with ``env.reset``). A resumed run gives exactly the numbers of an
uninterrupted one.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gymnasium
import numpy as np
import torch

from chladni_models.core.task import (
    EVAL_EVERY,
    EVAL_MAX_PLAYS,
    EVAL_ROLLOUTS,
    RETURN_PLAYS,
    TRAIN_MAX_PLAYS,
    EpisodeSummary,
    Task,
    keep_last_known,
    reached,
    summarise,
)
from chladni_models.learning.algorithms import make_learner
from chladni_models.learning.base import (
    EpisodeRecord,
    Learner,
    TrainingStateError,
    Transitions,
    from_tensor,
    probe_states,
    to_tensor,
)

__all__ = ["EvaluationResult", "TrainingResult", "TrainingState", "evaluate", "run_episode", "train"]

logger = logging.getLogger(__name__)


def run_episode(env: Any, policy: Callable[[np.ndarray], int], task: Task, max_plays: int,
            seed: int | None = None, on_reset: Callable[[], None] | None = None) -> tuple[Transitions, bool]:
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
    on_reset : callable, optional
        Called after ``env.reset``, before the first play: a policy that remembers its episode's plays (the
        ``plan`` learner's greedy policy, ``begin_rollout``) starts a new one.

    Returns
    -------
    batch : Transitions
        The episode's plays (goal = the task's target). ``truncated`` marks a play limit that ended the episode
        without it terminating (a last play that also terminated is ``terminal`` only).
    success : bool
        Whether the episode ended with every particle within tolerance of its target.
    """
    obs, _ = env.reset(seed=seed)
    if on_reset is not None:
        on_reset()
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
        Summed reward of the first 60 plays (:data:`~chladni_models.core.task.RETURN_PLAYS`), mm.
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
        """The summary of the rollouts (:func:`chladni_models.core.task.summarise`)."""
        return summarise(self.success, self.off_plate, self.plays, self.return_60, self.max_plays)


#: A policy of several rollouts at once: positions (m, P, 2) mm, the rollouts' numbers (m,) and whether this is
#: a rollout's first play (m,) -> notes (m,) (see :func:`evaluate`).
BatchPolicy = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def evaluate(env: Any, policy: Callable[[np.ndarray], int], task: Task, rollouts: int, max_plays: int,
             seed: int, on_reset: Callable[[], None] | None = None,
             batch_policy: BatchPolicy | None = None) -> EvaluationResult:
    """``rollouts`` episodes of ``policy`` from reset seeds ``seed, seed + 1, ...``, at most ``max_plays`` plays
    each: the per-rollout results. ``on_reset`` is called at the start of each (see :func:`run_episode`).

    On a vector environment without autoreset (:class:`~chladni_models.simulation.env.PlateVectorEnv`, as
    ``gymnasium.make_vec`` builds it) the rollouts are played ``env.num_envs`` at a time, rollout ``i`` still the
    episode of reset seed ``seed + i``: the same results as one at a time on the single environment, in a
    fraction of the time. ``batch_policy`` then chooses the notes of all the rollouts that go on at once (a
    policy that remembers its rollout's plays, such as the ``plan`` learner's greedy policy, keeps one memory per
    rollout: ``PlanLearner.act_rollouts``); without it, ``policy`` is asked for each rollout in turn, which gives
    the numbers of one rollout at a time only for a policy that is a function of the positions (no memory, so
    ``on_reset`` None, and no random draws: the greedy policies of ``nfq``, ``nfq-mlp`` and ``nfq-paper``).

    Raises
    ------
    ValueError
        A vector environment that resets its episodes itself, or one with ``on_reset`` and no ``batch_policy``.
    """
    if isinstance(env, gymnasium.vector.VectorEnv):
        return _evaluate_vector(env, policy, task, rollouts, max_plays, seed, on_reset, batch_policy)
    success = np.zeros(rollouts, bool)
    plays = np.zeros(rollouts, np.int64)
    ret60 = np.zeros(rollouts)
    off = np.zeros(rollouts, bool)
    for i in range(rollouts):
        batch, ok = run_episode(env, policy, task, max_plays, seed=seed + i, on_reset=on_reset)
        success[i], plays[i] = ok, len(batch)
        ret60[i] = batch.reward[:RETURN_PLAYS].sum()
        off[i] = bool(batch.terminal[-1]) and not ok if len(batch) else False
    return EvaluationResult(success, plays, ret60, off, int(max_plays))


def _evaluate_vector(env: Any, policy: Callable[[np.ndarray], int], task: Task, rollouts: int, max_plays: int,
                     seed: int, on_reset: Callable[[], None] | None,
                     batch_policy: BatchPolicy | None) -> EvaluationResult:
    """:func:`evaluate` on a vector environment: ``env.num_envs`` rollouts at a time, the numbers of
    :func:`run_episode` per rollout (each rollout's rewards are summed as its own array is)."""
    if env.metadata.get("autoreset_mode") != gymnasium.vector.AutoresetMode.DISABLED:
        raise ValueError("evaluate needs a vector environment without autoreset "
                         f"(autoreset_mode DISABLED), got {env.metadata.get('autoreset_mode')!r}")
    if batch_policy is None and on_reset is not None:
        raise ValueError("a policy that keeps a state per rollout (on_reset) needs batch_policy on a vector "
                         "environment")
    n, p = int(env.num_envs), task.n_particles
    goal = np.asarray(task.target_mm, float).reshape(p, 2)
    success = np.zeros(rollouts, bool)
    plays = np.zeros(rollouts, np.int64)
    ret60 = np.zeros(rollouts)
    off = np.zeros(rollouts, bool)
    for first_rollout in range(0, rollouts, n):
        ids = np.arange(first_rollout, min(first_rollout + n, rollouts))
        m = len(ids)
        mask = np.arange(n) < m
        seeds = [seed + int(i) for i in ids] + [None] * (n - m)
        obs, _ = env.reset(seed=seeds, options={"reset_mask": mask})
        xy = np.asarray(obs, dtype=float).reshape(n, p, 2)
        live = mask.copy()
        first = mask.copy()
        rewards: list[list[float]] = [[] for _ in range(m)]
        actions = np.zeros(n, np.int64)
        while live.any():
            idx = np.flatnonzero(live)
            if batch_policy is not None:
                actions[idx] = np.asarray(batch_policy(xy[idx], ids[idx], first[idx]), np.int64)
            else:
                actions[idx] = [int(policy(xy[i])) for i in idx]
            first[:] = False
            obs, reward, terminated, truncated, _ = env.step(actions)
            nxt = keep_last_known(xy[idx], np.asarray(obs, dtype=float).reshape(n, p, 2)[idx])
            for j, i in enumerate(idx):
                rewards[i].append(float(reward[i]))
                term = bool(terminated[i])
                if term or bool(truncated[i]) or len(rewards[i]) == max_plays:
                    live[i] = False
                    ok = term and bool(reached(nxt[j], goal, task.tolerance_mm))
                    r = ids[i]
                    success[r], plays[r], off[r] = ok, len(rewards[i]), term and not ok
                    ret60[r] = np.array(rewards[i], float)[:RETURN_PLAYS].sum()
            xy[idx] = nxt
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


@dataclass
class TrainingState:
    """Where :func:`train` stands after a completed episode: everything it needs to continue exactly.

    Attributes
    ----------
    episode : int
        Episodes completed.
    learner : dict
        The learner's :meth:`~chladni_models.learning.Learner.training_state`.
    env_rng : dict
        State of the training environment's generator (``env.np_random.bit_generator.state``).
    q_before : array (n_probes, A)
        Q at the probe states after the last episode (where the next delta_Q is measured from).
    log : list of EpisodeRecord
        The learning log so far.
    checkpoints : dict
        Episode -> summary of the greedy evaluation after it, so far.
    q_snapshots : dict
        Episode -> weights after it, so far.
    """

    episode: int
    learner: dict[str, Any]
    env_rng: dict[str, Any]
    q_before: np.ndarray
    log: list[EpisodeRecord] = field(default_factory=list)
    checkpoints: dict[int, EpisodeSummary] = field(default_factory=dict)
    q_snapshots: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Tensors and plain Python values only, for ``torch.save`` and ``torch.load(weights_only=True)``."""
        return {"episode": int(self.episode), "learner": self.learner, "env_rng": self.env_rng,
                "q_before": to_tensor(self.q_before),
                "log": [(int(r.episode), float(r.return_), int(r.plays), bool(r.success), int(r.n_transitions),
                         float(r.delta_q), float(r.epsilon)) for r in self.log],
                "checkpoints": {int(k): {f: v.item() if hasattr(v, "item") else v for f, v in s.as_dict().items()}
                                for k, s in self.checkpoints.items()},
                "q_snapshots": {int(k): dict(v) for k, v in self.q_snapshots.items()}}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainingState:
        """The state saved by :meth:`to_dict`.

        Raises
        ------
        TrainingStateError
            ``data`` lacks a field or holds one of the wrong kind.
        """
        try:
            return cls(episode=int(data["episode"]), learner=data["learner"], env_rng=data["env_rng"],
                       q_before=from_tensor(data["q_before"]),
                       log=[EpisodeRecord(*row) for row in data["log"]],
                       checkpoints={int(k): EpisodeSummary(**v) for k, v in data["checkpoints"].items()},
                       q_snapshots={int(k): dict(v) for k, v in data["q_snapshots"].items()})
        except (KeyError, TypeError, AttributeError) as exc:
            raise TrainingStateError(f"not a training state ({type(exc).__name__}: {exc})") from None


def train(env: Any, task: Task, config: Any, episodes: int, seed: int, max_plays: int = TRAIN_MAX_PLAYS,
          eval_env: Any = None, eval_every: int = EVAL_EVERY, eval_rollouts: int = EVAL_ROLLOUTS,
          eval_max_plays: int = EVAL_MAX_PLAYS,
          snapshot_episodes: tuple[int, ...] = (), progress: bool = False, checkpoint_every: int = 0,
          on_checkpoint: Callable[[TrainingState], None] | None = None,
          resume: TrainingState | None = None) -> TrainingResult:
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
        Evaluate the greedy policy every ``eval_every`` episodes (and after the last one; 0: never),
        ``eval_rollouts`` rollouts of at most ``eval_max_plays`` plays. The rollouts draw from their own reset
        seeds and play greedily, so they change nothing of the training.
    snapshot_episodes : tuple of int
        Episodes after which a copy of the weights is kept (for the report's Q maps).
    progress : bool
        Show a tqdm progress bar on stderr.
    checkpoint_every : int
        Call ``on_checkpoint`` every this many episodes and after the last one (0: never).
    on_checkpoint : callable, optional
        Receives a :class:`TrainingState` (copies: it may be kept or saved as it is); taking one changes
        nothing of the training.
    resume : TrainingState, optional
        Continue from this state, taken by a run with the same ``env`` (a new instance of it), ``task``,
        ``config``, ``episodes``, ``seed`` and play and evaluation settings: the log, weights and evaluations are
        exactly those of an uninterrupted run.

    Raises
    ------
    InvalidParameterError
        ``config`` does not fit ``task`` (a network or lattice too large; a :class:`ValueError`).
    TrainingStateError
        ``resume`` is not a state of this algorithm and task, or is past ``episodes`` (a :class:`ValueError`).
    """
    from tqdm import tqdm

    n_notes = int(env.action_space.n)
    learner = make_learner(task, n_notes, config, seed)
    result = TrainingResult(learner)
    probes = probe_states(task)
    env_seed = int(np.random.default_rng(seed).integers(2**31))
    done = 0
    if resume is None:
        q_before = learner.q_values(probes)
    else:
        if not 1 <= resume.episode <= episodes or len(resume.log) != resume.episode:
            raise TrainingStateError(f"cannot resume a run of {episodes} episodes after episode {resume.episode} "
                                     f"(log of {len(resume.log)} episodes)")
        learner.load_training_state(resume.learner)
        if learner.episode != resume.episode:
            raise TrainingStateError(f"the learner's state is at episode {learner.episode}, the loop's at "
                                     f"{resume.episode}")
        q_before = np.array(resume.q_before, copy=True, order="K")  # its layout: the mean of delta_Q sums in it
        if q_before.shape != (len(probes), n_notes):
            raise TrainingStateError(f"training state for another task: Q at the probes is {q_before.shape}")
        # The first episode reset the environment with env_seed; later ones continue its generator.
        env.np_random.bit_generator.state = copy.deepcopy(resume.env_rng)
        result.log = list(resume.log)
        result.checkpoints = dict(resume.checkpoints)
        result.q_snapshots = dict(resume.q_snapshots)
        done = resume.episode
        logger.info("resuming after episode %d of %d", done, episodes)
    bar = tqdm(range(done + 1, episodes + 1), desc=f"train {learner.algo}", disable=None if progress else True,
               unit="episode", initial=done, total=episodes)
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
        if eval_env is not None and eval_every > 0 and (episode % eval_every == 0 or episode == episodes):
            ev = evaluate(eval_env, lambda xy: learner.act(xy, explore=False), task, eval_rollouts,
                          eval_max_plays, seed=seed * 1000 + 7, on_reset=getattr(learner, "begin_rollout", None),
                          batch_policy=getattr(learner, "act_rollouts", None))
            result.checkpoints[episode] = ev.summary()
            bar.set_postfix(success=f"{result.checkpoints[episode].success_rate:.2f}")
            logger.debug("episode %d: greedy success %.2f", episode, result.checkpoints[episode].success_rate)
        if on_checkpoint is not None and checkpoint_every > 0 and (episode % checkpoint_every == 0
                                                                   or episode == episodes):
            on_checkpoint(TrainingState(episode, learner.training_state(),
                                        copy.deepcopy(env.np_random.bit_generator.state), q_before.copy(order="K"),
                                        list(result.log), dict(result.checkpoints), dict(result.q_snapshots)))
    return result
