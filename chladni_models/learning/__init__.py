"""Model-free control by Neural Fitted Q iteration: the learners, one per file, and the interaction loop.

Three algorithms, by name (``chladni train --algo``, :data:`ALGORITHMS`):

``nfq`` (the default; :mod:`.rbf`: :class:`RBFConfig`, :class:`RBFNetwork`, :class:`RBFLearner`)
    Fitted Q iteration with gamma = 0 on a normalised Gaussian RBF network whose per-note output is the mean
    move of a particle, fitted exactly by ridge regression: the closed form of a goal-conditioned Q-network
    relabelled with every goal. Goal-directed exploration; any number of particles.
``nfq-mlp`` (:mod:`.mlp`: :class:`MLPConfig`, :class:`EnsembleMLP`, :class:`MLPLearner`)
    The measured alternative: one goal-conditioned tanh MLP with one output per note, hindsight relabelling,
    fitted-Q iterations against a frozen copy, clipped double-Q over a small ensemble, any gamma.
``nfq-paper`` (:mod:`.paper`: :class:`PaperConfig`, :class:`PaperNetworks`, :func:`levenberg_marquardt`,
:class:`PaperLearner`)
    The lab's published Algorithm 1 (Latifi et al., IEEE Access 2020): one 2P-7-1 network per note refitted by
    Levenberg-Marquardt after every episode to ``R + gamma * max_b Q_{k-1}(s', b)``.

The other files: :mod:`.base` (what the learners share: :class:`Transitions`, :class:`EpisodeRecord`, input
scaling, probe states, the :class:`Learner` protocol, the linear epsilon decay) and :mod:`.loop`
(:func:`run_episode`, :func:`evaluate`, :func:`train`, and :class:`TrainingState`: the checkpoints that a
run resumes from). This module holds the registry and the configuration helpers.

The learners see only the environment: observations (particle positions in mm), Discrete actions (notes),
the paper's progress reward and the episode ends, through ``env.reset`` and ``env.step``. They import nothing
of the plate model, the simulator, the environment or the controllers; the episode rules come from
:mod:`chladni_models.task`, and the task itself (targets, tolerance, nominal start) is given by the user, as on
the real rig. Everything is seeded through explicit generators (no global state): the same seed gives the same
networks and the same numbers. The design choices and measurements are in ``docs/learning.md``.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, NamedTuple

from ..task import Task
from .base import (
    CheckedConfig,
    EpisodeRecord,
    Interval,
    Learner,
    LinearEpsilonConfig,
    TrainingStateError,
    Transitions,
    probe_states,
    scale_inputs,
)
from .lattice import Lattice, solve_values
from .loop import EvaluationResult, TrainingResult, TrainingState, evaluate, run_episode, train
from .mlp import EnsembleMLP, MLPConfig, MLPLearner
from .paper import PaperConfig, PaperLearner, PaperNetworks, levenberg_marquardt, q_targets_paper
from .plan import MoveStatistics, PlanConfig, PlanLearner
from .rbf import RBFConfig, RBFLearner, RBFNetwork

__all__ = [
    "ALGORITHMS",
    "DEFAULT_ALGORITHM",
    "Algorithm",
    "CheckedConfig",
    "EnsembleMLP",
    "EpisodeRecord",
    "EvaluationResult",
    "Interval",
    "Lattice",
    "Learner",
    "LinearEpsilonConfig",
    "MLPConfig",
    "MLPLearner",
    "MoveStatistics",
    "PaperConfig",
    "PaperLearner",
    "PaperNetworks",
    "PlanConfig",
    "PlanLearner",
    "RBFConfig",
    "RBFLearner",
    "RBFNetwork",
    "TrainingResult",
    "TrainingState",
    "TrainingStateError",
    "Transitions",
    "algorithm_of",
    "config_from_dict",
    "config_to_dict",
    "evaluate",
    "levenberg_marquardt",
    "make_learner",
    "probe_states",
    "q_targets_paper",
    "run_episode",
    "scale_inputs",
    "solve_values",
    "train",
]

logger = logging.getLogger(__name__)


class Algorithm(NamedTuple):
    """One learning algorithm of the registry.

    Attributes
    ----------
    name : str
        Its name (``chladni train --algo``, ``policy.json``'s ``algo``).
    config_class : type
        Its configuration dataclass (one documented field per hyper-parameter).
    learner_class : type
        Its learner, built as ``learner_class(task, n_notes, config, seed)``.
    default_episodes : int
        Training episodes when none are asked for.
    summary : str
        One line for help texts.
    """

    name: str
    config_class: type
    learner_class: type
    default_episodes: int
    summary: str


#: The algorithms by name, in the order of the command line's choices (the first is the default).
ALGORITHMS: dict[str, Algorithm] = {
    RBFLearner.algo: Algorithm(RBFLearner.algo, RBFConfig, RBFLearner, 20,
                               "RBF network of each note's mean move, gamma 0, goal-directed exploration"),
    MLPLearner.algo: Algorithm(MLPLearner.algo, MLPConfig, MLPLearner, 20,
                               "goal-conditioned ensemble MLP, hindsight relabelling, fitted-Q iterations"),
    PaperLearner.algo: Algorithm(PaperLearner.algo, PaperConfig, PaperLearner, 200,
                                 "the paper's Algorithm 1: a 2P-7-1 network per note refitted by LM"),
    PlanLearner.algo: Algorithm(PlanLearner.algo, PlanConfig, PlanLearner, 100,
                                "value iteration on each note's learnt mean move and spread, optimistic "
                                "exploration"),
}
#: The algorithm used when none is named.
DEFAULT_ALGORITHM = next(iter(ALGORITHMS))


def _algorithm(name: str) -> Algorithm:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; expected one of {', '.join(ALGORITHMS)}") from None


def algorithm_of(config: Any) -> Algorithm:
    """The registry entry whose configuration class ``config`` is an instance of.

    Raises
    ------
    TypeError
        When ``config`` is no algorithm's configuration.
    """
    for algorithm in ALGORITHMS.values():
        if type(config) is algorithm.config_class:
            return algorithm
    raise TypeError(f"not a learner configuration: {config!r}")


def make_learner(task: Task, n_notes: int, config: Any, seed: int) -> Learner:
    """The learner of ``config``'s algorithm for ``task`` with ``n_notes`` notes, seeded with ``seed``."""
    return algorithm_of(config).learner_class(task, n_notes, config, seed)


def config_from_dict(algo: str, values: dict[str, Any] | None = None) -> Any:
    """The configuration of ``algo`` from a JSON-like dict (missing keys take their defaults; lists become
    tuples where the field's default is a tuple).

    Raises
    ------
    ValueError
        An unknown algorithm, or keys that are no field of its configuration (the message names them); a
        :class:`~chladni_models.errors.InvalidParameterError` for a value out of its range or of the wrong type
        (:class:`CheckedConfig`).
    """
    cls = _algorithm(algo).config_class
    values = dict(values or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"unknown {algo} setting(s): {', '.join(unknown)}")
    for key, value in values.items():
        if isinstance(value, list) and isinstance(fields[key].default, tuple):
            values[key] = tuple(value)
    return cls(**values)


def config_to_dict(config: Any) -> dict[str, Any]:
    """JSON-ready form of a configuration: every field, tuples as lists (inverse of :func:`config_from_dict`)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}
