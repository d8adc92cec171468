"""Stage 4: model-free control, the learners (one per file) and the interaction loop.

Four algorithms, by name (``chladni train --algo``, :data:`ALGORITHMS`):

``nfq`` (the default; :mod:`.nfq`: :class:`RBFConfig`, :class:`RBFNetwork`, :class:`RBFLearner`)
    Fitted Q iteration with gamma = 0 on a normalised Gaussian RBF network whose per-note output is the mean
    move of a particle, fitted exactly by ridge regression: the closed form of a goal-conditioned Q-network
    relabelled with every goal. Goal-directed exploration; any number of particles.
``nfq-mlp`` (:mod:`.nfq_mlp`: :class:`MLPConfig`, :class:`EnsembleMLP`, :class:`MLPLearner`)
    The alternative kept to compare against: one goal-conditioned tanh MLP with one output per note, hindsight
    relabelling, fitted-Q iterations against a frozen copy, clipped double-Q over a small ensemble, any gamma.
``nfq-paper`` (:mod:`.nfq_paper`: :class:`PaperConfig`, :class:`PaperNetworks`, :func:`levenberg_marquardt`,
:class:`PaperLearner`)
    The lab's published Algorithm 1 (Latifi et al., IEEE Access 2020): one 2P-7-1 network per note refitted by
    Levenberg-Marquardt after every episode to ``R + gamma * max_b Q_{k-1}(s', b)``.
``plan`` (:mod:`.plan`: :class:`PlanConfig`, :class:`MoveStatistics`, :class:`PlanLearner`; with
:mod:`.plan_memory` and :mod:`.lattice`)
    Value iteration on each note's learnt mean move and spread, optimism where the data are thin driving the
    exploration.

The other files: :mod:`.base` (what the learners share: :class:`Transitions`, :class:`EpisodeRecord`, input
scaling, probe states, the :class:`Learner` protocol, the linear epsilon decay) and :mod:`.loop`
(:func:`train`, :func:`run_episode`, and :class:`TrainingState`: the checkpoints that a run resumes from;
its episodes are played by :mod:`chladni_models.core.episodes`), and :mod:`.algorithms` (the registry by
name and the configuration helpers).

The learners see only the environment: observations (particle positions in mm), Discrete actions (notes),
the paper's progress reward and the episode ends, through ``env.reset`` and ``env.step``. They import nothing
of the plate model, the simulator, the environment or the controllers; the episode rules come from
:mod:`chladni_models.core.task`, and the task itself (targets, tolerance, nominal start) is given by the user, as on
the real rig. Everything is seeded through explicit generators (no global state): the same seed gives the same
networks and the same numbers. The design choices and measurements are in ``docs/learning.md``.
"""

from __future__ import annotations

from chladni_models.learning.algorithms import (
    ALGORITHMS,
    DEFAULT_ALGORITHM,
    Algorithm,
    algorithm_of,
    config_from_dict,
    config_to_dict,
    make_learner,
)
from chladni_models.learning.base import (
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
from chladni_models.learning.lattice import Lattice
from chladni_models.learning.loop import TrainingResult, TrainingState, run_episode, train
from chladni_models.learning.nfq import RBFConfig, RBFLearner, RBFNetwork
from chladni_models.learning.nfq_mlp import EnsembleMLP, MLPConfig, MLPLearner
from chladni_models.learning.nfq_paper import (
    PaperConfig,
    PaperLearner,
    PaperNetworks,
    levenberg_marquardt,
    q_targets_paper,
)
from chladni_models.learning.plan import MoveStatistics, PlanConfig, PlanLearner

__all__ = [
    "ALGORITHMS",
    "DEFAULT_ALGORITHM",
    "Algorithm",
    "CheckedConfig",
    "EnsembleMLP",
    "EpisodeRecord",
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
    "levenberg_marquardt",
    "make_learner",
    "probe_states",
    "q_targets_paper",
    "run_episode",
    "scale_inputs",
    "train",
]

