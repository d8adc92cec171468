"""The learners' registry: every algorithm by its ``--algo`` name, with its configuration and defaults, and the
configuration's JSON form (what ``policy.json`` and ``chladni train --set`` hold).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, NamedTuple

from chladni_models.core.task import Task
from chladni_models.learning.base import Learner
from chladni_models.learning.nfq import RBFConfig, RBFLearner
from chladni_models.learning.nfq_mlp import MLPConfig, MLPLearner
from chladni_models.learning.nfq_paper import PaperConfig, PaperLearner
from chladni_models.learning.plan import PlanConfig, PlanLearner

__all__ = ["ALGORITHMS", "DEFAULT_ALGORITHM", "Algorithm", "algorithm_of", "config_from_dict", "config_to_dict",
           "make_learner"]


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
    retired : dict
        Settings that have left the library, each with the value at which it changed nothing (:data:`ANY`: none
        of its values did, the setting it qualified being retired too). Stored run folders that hold them at
        those values still read (:func:`config_from_dict`); their measurements are in docs/learning.md.
    """

    name: str
    config_class: type
    learner_class: type
    default_episodes: int
    summary: str
    retired: Mapping[str, Any] = MappingProxyType({})


#: A retired setting any of whose values changed nothing (see :attr:`Algorithm.retired`).
ANY = object()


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
                                "exploration",
                                retired={"start_plan": True, "greedy_spread": 0.0, "memory_surprise": 0.0,
                                         "plan_spread": False, "frontier_fraction": 0.0, "frontier_plays": ANY,
                                         "frontier_stretch_plays": ANY, "frontier_from_episode": ANY}),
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
    tuples where the field's default is a tuple; retired settings at values that changed nothing are dropped,
    :attr:`Algorithm.retired`).

    Raises
    ------
    ValueError
        An unknown algorithm, keys that are no field of its configuration (the message names them), or a retired
        setting at a value that changed what the learner did; a
        :class:`~chladni_models.core.errors.InvalidParameterError` for a value out of its range or of the wrong type
        (:class:`CheckedConfig`).
    """
    algorithm = _algorithm(algo)
    cls = algorithm.config_class
    values = dict(values or {})
    for key in sorted(set(values) & set(algorithm.retired)):
        inert = algorithm.retired[key]
        value = values.pop(key)
        if inert is not ANY and value != inert:
            raise ValueError(f"{algo} setting {key}={value!r} has left the library (it is read only at "
                             f"{inert!r}; docs/learning.md has its measurements): train the run again without it")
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
