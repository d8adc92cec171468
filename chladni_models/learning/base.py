"""What the learners share: transition batches, the learning-log record, input scaling, probe states, the
:class:`Learner` protocol, the checks of the configurations' values (:class:`CheckedConfig`), the linear epsilon
decay of the ``nfq`` and ``nfq-mlp`` configurations, the error of a training state that does not fit, and the
conversions of training state (numpy arrays and generators) to what ``torch.load(weights_only=True)`` reads
back.

Positions are mm (origin at the plate's top-left corner, x right, y down); a batch of ``n`` states of ``P``
particles is an array (n, P, 2).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import logging
import math
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch

from chladni_models.core.errors import InvalidParameterError
from chladni_models.core.task import Task

__all__ = ["CheckedConfig", "EpisodeRecord", "Interval", "Learner", "LinearEpsilonConfig", "TrainingStateError",
           "Transitions", "probe_states", "scale_inputs"]

logger = logging.getLogger(__name__)


class TrainingStateError(ValueError):
    """A training state (a checkpoint) that is not one of this learner, task and configuration; the message says
    what differs."""


@dataclass(frozen=True)
class Interval:
    """The range of a numeric setting, as scikit-learn's ``Interval``: ``low`` to ``high`` (None: unbounded),
    ``closed`` "both", "left", "right" or "neither". Values must also be finite."""

    low: float | None
    high: float | None = None
    closed: str = "both"

    def __contains__(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        low_ok = self.low is None or (value >= self.low if self.closed in ("both", "left") else value > self.low)
        high_ok = self.high is None or (value <= self.high if self.closed in ("both", "right")
                                        else value < self.high)
        return low_ok and high_ok

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>=' if self.closed in ('both', 'left') else '>'} {self.low:g}"
        left = "[" if self.closed in ("both", "left") else "("
        right = "]" if self.closed in ("both", "right") else ")"
        return f"in {left}{self.low:g}, {self.high:g}{right}"


#: The ranges most settings take.
POSITIVE = Interval(0.0, closed="neither")
NON_NEGATIVE = Interval(0.0)
AT_LEAST_ONE = Interval(1.0)
PROBABILITY = Interval(0.0, 1.0)


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_problem(value: Any, hint: Any) -> str | None:
    """What is wrong with the type of ``value`` for a field annotated ``hint`` (None: nothing)."""
    if hint is bool:
        return None if isinstance(value, bool) else "must be true or false"
    if hint is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else "must be an integer"
    if hint is float:
        return None if isinstance(value, int | float) and not isinstance(value, bool) else "must be a number"
    if hint is str:
        return None if isinstance(value, str) else "must be a string"
    if typing.get_origin(hint) is tuple:
        (item, *_) = typing.get_args(hint)
        if not isinstance(value, tuple) or any(_type_problem(v, item) for v in value):
            return f"must be a list of {item.__name__}s"
        return None
    return None


class CheckedConfig:
    """Checks the values of a configuration dataclass when it is built, as scikit-learn checks an estimator's
    parameters: each field's type from its annotation (an int is a float, a bool is neither), and the range
    (:class:`Interval`) or choices (a tuple of strings) in the class's ``_parameter_constraints`` (every numeric
    or string field has one; a list field's entries are checked against it).

    Raises
    ------
    InvalidParameterError
        The first field whose value is wrong: its name, the rule and the value.
    """

    _parameter_constraints: ClassVar[dict[str, Any]] = {}

    def __post_init__(self) -> None:
        hints = _field_types(type(self))
        for field in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, field.name)
            problem = _type_problem(value, hints[field.name])
            if problem is not None:
                raise InvalidParameterError(field.name, f"{problem}, got {_shown(value)}")
            rule = self._parameter_constraints.get(field.name)
            values = value if isinstance(value, tuple) else (value,)
            if isinstance(rule, Interval):
                entries = "a list of entries " if isinstance(value, tuple) else ""
                for v in values:
                    if not math.isfinite(v):
                        raise InvalidParameterError(field.name, f"must be {entries}finite, got {_shown(value)}")
                    if v not in rule:
                        raise InvalidParameterError(field.name, f"must be {entries}{rule}, got {_shown(value)}")
            elif isinstance(rule, tuple) and value not in rule:
                raise InvalidParameterError(field.name, f"must be one of {', '.join(map(_shown, rule))}, got "
                                                        f"{_shown(value)}")


def _shown(value: Any) -> str:
    """A setting's value as it is typed in JSON (``--set``, sweep files): true, "text", [1, 2]."""
    try:
        return json.dumps(list(value) if isinstance(value, tuple) else value)
    except (TypeError, ValueError):
        return repr(value)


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

    def to_tensors(self) -> dict[str, torch.Tensor]:
        """The batch as tensors (copies, same dtypes and values), by field name: for a checkpoint."""
        return {name: to_tensor(value) for name, value in zip(self._fields, self, strict=True)}

    @classmethod
    def from_tensors(cls, state: dict[str, torch.Tensor]) -> Transitions:
        """The batch saved by :meth:`to_tensors`."""
        return cls(*(from_tensor(state[name]) for name in cls._fields))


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


def to_tensor(array: np.ndarray) -> torch.Tensor:
    """A copy of ``array`` as a CPU tensor of the same dtype, values and memory layout (checkpoints hold tensors,
    not numpy arrays, because ``torch.load(weights_only=True)`` reads only tensors and plain Python values)."""
    return torch.from_numpy(np.array(array, copy=True, order="K"))


def from_tensor(tensor: torch.Tensor) -> np.ndarray:
    """A numpy copy (own, writable memory) of a tensor saved by :func:`to_tensor`, in the memory layout it was
    saved in: numpy sums an array in memory order, so a row-major copy of a column-major array (the paper
    learner's Q) would round its mean differently and a resumed run would drift from an uninterrupted one."""
    return tensor.detach().cpu().numpy().copy(order="K")


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """The state of a numpy Generator (its bit generator's ``state``: plain ints and strings), a copy."""
    return copy.deepcopy(rng.bit_generator.state)


def set_generator_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    """Put ``rng`` in the state saved by :func:`generator_state`; its next draws are those that followed then."""
    rng.bit_generator.state = copy.deepcopy(state)


def check_training_state(learner: Any, state: dict[str, Any]) -> None:
    """Refuse a training state saved by another algorithm or for other shapes than ``learner``'s.

    Raises
    ------
    TrainingStateError
        ``state`` is not a dict of ``learner``'s algorithm.
    """
    if not isinstance(state, dict) or state.get("algo") != learner.algo:
        got = state.get("algo") if isinstance(state, dict) else type(state).__name__
        raise TrainingStateError(f"training state of {got!r}, not of {learner.algo!r}")


def array_like(tensor: torch.Tensor, like: np.ndarray, name: str) -> np.ndarray:
    """A numpy copy of ``tensor`` that must have the shape and dtype of ``like`` (the array it restores).

    Raises
    ------
    TrainingStateError
        Another shape or dtype: the state of a learner with another task, notes or configuration.
    """
    array = from_tensor(tensor)
    if array.shape != like.shape or array.dtype != like.dtype:
        raise TrainingStateError(f"training state: {name} is {array.dtype} {array.shape}, expected {like.dtype} "
                                 f"{like.shape}")
    return array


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
class LinearEpsilonConfig(CheckedConfig):
    """Exploration probability decaying linearly over the first episodes (shared by ``nfq`` and ``nfq-mlp``)."""

    _parameter_constraints: ClassVar[dict[str, Any]] = {
        "epsilon_start": PROBABILITY, "epsilon_end": PROBABILITY, "epsilon_decay_episodes": NON_NEGATIVE}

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

    A learner whose greedy policy remembers its episode's plays also has ``begin_rollout()``, which the greedy
    rollouts call after each reset (``on_reset`` of :func:`~chladni_models.learning.loop.run_episode`).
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
        """Weights to save (tensors): what the greedy policy needs (``policy.pt``, the Q snapshots)."""
        ...

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore weights saved by :meth:`state_dict`."""
        ...

    def training_state(self) -> dict[str, Any]:
        """Everything that training continues from, a copy: the weights and what the learner learns from (its
        transitions or sufficient statistics, optimiser state), its random generators' states, its exploration
        state and episode count. Tensors and plain Python values only (``torch.load(weights_only=True)``)."""
        ...

    def load_training_state(self, state: dict[str, Any]) -> None:
        """Continue from a :meth:`training_state` of a learner built with the same task, notes, configuration
        and seed: the next plays and fits are exactly those that followed then. Raises TrainingStateError for the state
        of another algorithm or other shapes."""
        ...
