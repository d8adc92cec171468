"""The training loop, :func:`train`: episodes played and learnt from, the greedy policy evaluated as it goes.

Episodes are played by the toolkit's one episode loop (:mod:`chladni_models.core.episodes`: every play through
``env.reset`` and ``env.step``), so the learners see observations (particle positions, mm), rewards and episode
ends, never the plate; :func:`run_episode` hands an episode to a learner as its :class:`Transitions`. The episode
rules (arrival, the play limits, the 60-play return, the summary of a set of episodes) are those of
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
from typing import Any

import numpy as np
import torch

from chladni_models.core.episodes import evaluate, play_episode
from chladni_models.core.task import (
    EVAL_EVERY,
    EVAL_MAX_PLAYS,
    EVAL_ROLLOUTS,
    TRAIN_MAX_PLAYS,
    EpisodeSummary,
    Task,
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

__all__ = ["TrainingResult", "TrainingState", "run_episode", "train"]

logger = logging.getLogger(__name__)


def run_episode(env: Any, policy: Callable[[np.ndarray], int], task: Task, max_plays: int,
                seed: int | None = None, on_reset: Callable[[], None] | None = None) -> tuple[Transitions, bool]:
    """Play one episode (:func:`chladni_models.core.episodes.play_episode`) and return it as the transitions a
    learner keeps.

    Returns
    -------
    batch : Transitions
        The episode's plays (goal = the task's target). ``truncated`` marks a play limit that ended the episode
        without it terminating (a last play that also terminated is ``terminal`` only).
    success : bool
        Whether the episode ended with every particle within tolerance of its target.
    """
    episode = play_episode(env, policy, task, max_plays, seed=seed, on_reset=on_reset)
    n, p = episode.plays, task.n_particles
    goal = np.asarray(task.target_mm, float).reshape(p, 2)
    terminal = np.zeros(n, bool)
    ended_by_limit = np.zeros(n, bool)
    if n:
        terminal[-1], ended_by_limit[-1] = episode.terminated, not episode.terminated
    batch = Transitions(episode.positions_mm[:-1].copy(), episode.notes, episode.rewards,
                        episode.positions_mm[1:].copy(), terminal, ended_by_limit,
                        np.broadcast_to(goal, (n, p, 2)).copy())
    return batch, episode.success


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
    from chladni_models.core.progress import progress_bar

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
    bar = progress_bar(range(done + 1, episodes + 1), desc=f"train {learner.algo}", disable=None if progress else True,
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
