"""The episode loop: notes chosen from the observed positions and played until the episode ends.

Every closed loop of the toolkit is :func:`play_episode` (one episode) or :func:`evaluate` (a set of them): a
training episode (:func:`chladni_models.learning.train`), the greedy rollouts of a learnt policy (``chladni
evaluate``, the report, sweeps), and the closed loop on a rig (``chladni control``, ``benchmarks/rig.py``). They
differ only in the Gymnasium environment behind them: :class:`~chladni_models.simulation.env.PlateEnv` on a
simulated plate or on a rig (the plate seam, :class:`~chladni_models.simulation.env.Rig`), or
:class:`~chladni_models.simulation.env.PlateVectorEnv` for many rollouts at once. The batched rollouts of the
model-based reference controllers (:func:`chladni_models.simulation.rollout`) apply the same play rule
(:func:`chladni_models.core.task.play_outcome`) to a batch of plates in one array.

Only ``env.reset`` and ``env.step`` are used. The chooser sees what the environment observes (positions (P, 2)
mm); a particle the environment reports no position for keeps its last known one. An episode ends when the
environment terminates it (every particle arrived, or one lost: :func:`chladni_models.core.task.episode_end`),
truncates it (its own play limit), or after ``max_plays``; it *arrived* when it terminated with every particle
within the task's tolerance of its target, and *lost* a particle when it terminated otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium
import numpy as np

from chladni_models.core.task import RETURN_PLAYS, EpisodeSummary, Task, keep_last_known, reached, summarise

__all__ = ["BatchPolicy", "Episode", "EvaluationResult", "evaluate", "play_episode"]

#: A chooser of several rollouts at once: positions (m, P, 2) mm, the rollouts' numbers (m,) and whether this is
#: a rollout's first play (m,) -> notes (m,) (see :func:`evaluate`).
BatchPolicy = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Episode:
    """One episode of :func:`play_episode`.

    Attributes
    ----------
    positions_mm : array (T + 1, P, 2)
        Observed positions before each play and after the last, mm.
    notes : int array (T,)
        The notes played.
    rewards : array (T,)
        The environment's reward of each play.
    terminated : bool
        The environment ended the episode (arrived or lost); otherwise a play limit did.
    success : bool
        Every particle ended within tolerance of its target.
    """

    positions_mm: np.ndarray
    notes: np.ndarray
    rewards: np.ndarray
    terminated: bool
    success: bool

    @property
    def plays(self) -> int:
        """Plays made."""
        return int(self.notes.size)

    @property
    def lost(self) -> bool:
        """The episode ended because a particle was lost."""
        return self.terminated and not self.success

    @property
    def return_60(self) -> float:
        """Summed reward of the first :data:`~chladni_models.core.task.RETURN_PLAYS` plays."""
        return float(self.rewards[:RETURN_PLAYS].sum())


def play_episode(env: Any, choose: Callable[[np.ndarray], int], task: Task, max_plays: int, *,
                 seed: int | None = None, on_reset: Callable[[], None] | None = None,
                 on_play: Callable[[int, np.ndarray], None] | None = None) -> Episode:
    """Play one episode of at most ``max_plays`` notes chosen by ``choose(xy_mm)`` (positions (P, 2) mm).

    Parameters
    ----------
    env : gymnasium.Env
        Its own play limit (Gymnasium's ``TimeLimit``) is respected; ``max_plays`` adds one of ours.
    choose : callable
        Positions (P, 2) mm -> note index.
    task : Task
        The target and tolerance that decide whether a terminated episode arrived.
    max_plays : int
        Plays at most.
    seed : int, optional
        Seed of ``env.reset``.
    on_reset : callable, optional
        Called after ``env.reset``, before the first play: a chooser that remembers its episode's plays (the
        ``plan`` learner's greedy policy, ``begin_rollout``) starts a new one.
    on_play : callable, optional
        Called after each play with the plays so far and the positions (P, 2) mm (e.g. a progress line).
    """
    obs, _ = env.reset(seed=seed)
    if on_reset is not None:
        on_reset()
    p = task.n_particles
    goal = np.asarray(task.target_mm, float).reshape(p, 2)
    xy = np.asarray(obs, dtype=float).reshape(p, 2)
    positions, notes, rewards = [xy], [], []
    terminated = success = False
    for t in range(max_plays):
        note = int(choose(xy))
        obs, reward, terminated, truncated, _info = env.step(note)
        xy = keep_last_known(xy, np.asarray(obs, dtype=float).reshape(p, 2))
        terminated = bool(terminated)
        success = terminated and bool(reached(xy, goal, task.tolerance_mm))
        positions.append(xy)
        notes.append(note)
        rewards.append(float(reward))
        if on_play is not None:
            on_play(t + 1, xy)
        if terminated or truncated:
            break
    return Episode(np.array(positions).reshape(-1, p, 2), np.array(notes, np.int64), np.array(rewards, float),
                   terminated, success)


class EvaluationResult(NamedTuple):
    """Rollouts of one chooser, per rollout (arrays (n_rollouts,)).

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

    @classmethod
    def concatenate(cls, parts: list[EvaluationResult]) -> EvaluationResult:
        """The rollouts of ``parts`` (of one play limit) in order, as one result."""
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls._fields[:4]),
                   int(parts[0].max_plays))


def evaluate(env: Any, choose: Callable[[np.ndarray], int], task: Task, rollouts: int, max_plays: int,
             seed: int, on_reset: Callable[[], None] | None = None, batch_policy: BatchPolicy | None = None, *,
             on_play: Callable[[int, np.ndarray], None] | None = None,
             on_episode: Callable[[int, Episode], None] | None = None) -> EvaluationResult:
    """``rollouts`` episodes of ``choose`` from reset seeds ``seed, seed + 1, ...``, at most ``max_plays`` plays
    each: the per-rollout results. ``on_reset`` and ``on_play`` are those of :func:`play_episode`;
    ``on_episode(i, episode)`` is called after rollout ``i``.

    On a vector environment without autoreset (:class:`~chladni_models.simulation.env.PlateVectorEnv`, as
    ``gymnasium.make_vec`` builds it) the rollouts are played ``env.num_envs`` at a time, rollout ``i`` still the
    episode of reset seed ``seed + i``: the same results as one at a time on the single environment, in a
    fraction of the time. ``batch_policy`` then chooses the notes of all the rollouts that go on at once (a
    policy that remembers its rollout's plays, such as the ``plan`` learner's greedy policy, keeps one memory per
    rollout: ``PlanLearner.act_rollouts``); without it, ``choose`` is asked for each rollout in turn, which gives
    the numbers of one rollout at a time only for a chooser that is a function of the positions (no memory, so
    ``on_reset`` None, and no random draws: the greedy policies of ``nfq``, ``nfq-mlp`` and ``nfq-paper``).

    Raises
    ------
    ValueError
        A vector environment that resets its episodes itself, one with ``on_reset`` and no ``batch_policy``, or
        one with per-play or per-episode callbacks.
    """
    if isinstance(env, gymnasium.vector.VectorEnv):
        if on_play is not None or on_episode is not None:
            raise ValueError("on_play and on_episode are for a single environment, not a vector one")
        return _evaluate_vector(env, choose, task, rollouts, max_plays, seed, on_reset, batch_policy)
    success = np.zeros(rollouts, bool)
    plays = np.zeros(rollouts, np.int64)
    ret60 = np.zeros(rollouts)
    off = np.zeros(rollouts, bool)
    for i in range(rollouts):
        episode = play_episode(env, choose, task, max_plays, seed=seed + i, on_reset=on_reset, on_play=on_play)
        success[i], plays[i], ret60[i], off[i] = episode.success, episode.plays, episode.return_60, episode.lost
        if on_episode is not None:
            on_episode(i, episode)
    return EvaluationResult(success, plays, ret60, off, int(max_plays))


def _evaluate_vector(env: Any, choose: Callable[[np.ndarray], int], task: Task, rollouts: int, max_plays: int,
                     seed: int, on_reset: Callable[[], None] | None,
                     batch_policy: BatchPolicy | None) -> EvaluationResult:
    """:func:`evaluate` on a vector environment: ``env.num_envs`` rollouts at a time, the numbers of
    :func:`play_episode` per rollout (each rollout's rewards are summed as its own array is)."""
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
                actions[idx] = [int(choose(xy[i])) for i in idx]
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
