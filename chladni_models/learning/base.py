"""What the learners share: transition batches, the learning-log record, input scaling, probe states, the
:class:`Learner` protocol and the linear epsilon decay of the ``nfq`` and ``nfq-mlp`` configurations.

Positions are mm (origin at the plate's top-left corner, x right, y down); a batch of ``n`` states of ``P``
particles is an array (n, P, 2).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch

from ..task import Task

__all__ = [
    "EpisodeRecord",
    "Learner",
    "LinearEpsilonConfig",
    "Transitions",
    "probe_states",
    "scale_inputs",
    "task_goals",
]

logger = logging.getLogger(__name__)


class Transitions(NamedTuple):
    """A batch of transitions, numpy arrays with a leading batch axis of length n.

    Attributes
    ----------
    state_mm, next_state_mm : array (n, P, 2)
        Positions before and after each play, mm.
    action : int array (n,)
        Note indices.
    reward : array (n,)
        Reward of each play, mm.
    terminal : bool array (n,)
        True where the episode ended there (success or a particle off the plate): no bootstrapping.
    truncated : bool array (n,)
        True where the play limit ended the episode (and it did not also terminate).
    goal_mm : array (n, P, 2)
        The targets the reward refers to, mm.
    """

    state_mm: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_state_mm: np.ndarray
    terminal: np.ndarray
    truncated: np.ndarray
    goal_mm: np.ndarray

    @classmethod
    def empty(cls, n_particles: int) -> Transitions:
        """A batch of no transitions."""
        z = np.zeros((0, n_particles, 2))
        return cls(z, np.zeros(0, np.int64), np.zeros(0), z.copy(), np.zeros(0, bool), np.zeros(0, bool), z.copy())

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.action.shape[0])

    def concat(self, other: Transitions) -> Transitions:
        """This batch followed by ``other``."""
        return Transitions(*(np.concatenate([a, b]) for a, b in zip(self, other, strict=True)))


class EpisodeRecord(NamedTuple):
    """One row of the learning log.

    Attributes
    ----------
    episode : int
        1-based episode number.
    return_ : float
        Summed reward of the episode, mm.
    plays : int
        Plays in the episode.
    success : bool
        Whether every particle arrived.
    n_transitions : int
        Transitions stored so far (as observed, before any relabelling).
    delta_q : float
        RMS change of Q over the probe states during the episode's update (the paper's Eq. 10).
    epsilon : float
        Probability of a random note during the episode.
    """

    episode: int
    return_: float
    plays: int
    success: bool
    n_transitions: int
    delta_q: float
    epsilon: float


def scale_inputs(xy_mm: np.ndarray, task: Task) -> np.ndarray:
    """Positions (n, P, 2) mm -> network inputs in [-1, 1] over the plate, flattened to (n, 2P)."""
    size = np.asarray(task.plate_size_mm, float)
    return (2.0 * np.asarray(xy_mm, float) / size - 1.0).reshape(len(xy_mm), -1)


def task_goals(task: Task, xy_mm: np.ndarray) -> np.ndarray:
    """The task's targets broadcast to the states ``xy_mm`` (n, P, 2): array (n, P, 2) mm (read-only view)."""
    return np.broadcast_to(np.asarray(task.target_mm, float).reshape(-1, 2), np.shape(xy_mm))


def probe_states(task: Task, n: int = 256, margin_mm: float = 5.0, seed: int = 12345) -> np.ndarray:
    """Fixed states (n, P, 2) mm drawn uniformly (seeded) in the manipulation box, where delta_Q is measured."""
    lo, hi = task.box(margin_mm)
    rng = np.random.default_rng(seed)
    return lo + rng.random((n, *lo.shape)) * (hi - lo)


@dataclass(frozen=True)
class LinearEpsilonConfig:
    """Exploration probability decaying linearly over the first episodes (shared by ``nfq`` and ``nfq-mlp``)."""

    #: Probability of a random note in the first episode.
    epsilon_start: float = 1.0
    #: Probability of a random note from episode ``epsilon_decay_episodes`` on (linear in between).
    epsilon_end: float = 0.3
    #: Episodes over which the exploration probability decays linearly.
    epsilon_decay_episodes: int = 6

    def epsilon(self, episode: int) -> float:
        """Probability of a random note after ``episode`` completed episodes (0 = the first episode)."""
        if self.epsilon_decay_episodes <= 0:
            return self.epsilon_end
        frac = min(episode / self.epsilon_decay_episodes, 1.0)
        return self.epsilon_start + frac * (self.epsilon_end - self.epsilon_start)


@runtime_checkable
class Learner(Protocol):
    """What :func:`chladni_models.learning.train`, the policy files and the report need of a learner.

    Attributes
    ----------
    algo : str
        The algorithm's name in :data:`chladni_models.learning.ALGORITHMS`.
    task : Task
    n_notes : int
        Number of notes A (the environment's ``Discrete`` actions).
    config : dataclass
        The algorithm's configuration.
    data : Transitions
        Every transition observed so far.
    episode : int
        Episodes learnt from so far.
    """

    algo: str
    task: Task
    n_notes: int
    config: Any
    data: Transitions
    episode: int

    def act(self, xy_mm: np.ndarray, explore: bool) -> int:
        """The note to play at positions ``xy_mm`` (P, 2): greedy, or the training behaviour when ``explore``."""
        ...

    def q_values(self, xy_mm: np.ndarray, goal_mm: np.ndarray | None = None) -> np.ndarray:
        """Q of every note at positions (n, P, 2) for goals (n, P, 2) (default the task's targets): (n, A)."""
        ...

    def exploration(self) -> float:
        """Probability of a random note in the current episode."""
        ...

    def add_episode(self, episode: Transitions) -> None:
        """Learn from one more episode."""
        ...

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Weights to save (tensors)."""
        ...

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore weights saved by :meth:`state_dict`."""
        ...
