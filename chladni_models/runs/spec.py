"""The run specification: everything that decides a training run's numbers, with its defaults, defined and
serialised here only.

A :class:`RunSpec` is what ``chladni train`` is asked for (the task, the learner and its configuration, the
episodes, the seed, the play limits, the training start mode and the greedy evaluations during training) and the
sha256 of the plate model it trains on. It is stored twice in the life of a run, always through this class: as
the options of a run in progress (``RUN_DIR.partial/training.json``, :meth:`RunSpec.to_options`), and split in a
finished run's ``policy.json`` into its ``task``, the learner's fields and its ``training`` block
(:meth:`RunSpec.training`). Every reader asks for a spec or a :class:`~chladni_models.core.task.Task` instead of
parsing the JSON (:class:`~chladni_models.runs.folder.RunFolder`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from chladni_models import learning
from chladni_models.core.task import (
    EVAL_EVERY,
    EVAL_MAX_PLAYS,
    EVAL_ROLLOUTS,
    START_MODES,
    TOLERANCE_MM,
    TRAIN_MAX_PLAYS,
    TRAIN_START_MODE,
    Task,
)

__all__ = ["MAX_EVAL_ROLLOUTS", "MAX_SEED", "OPTION_KEYS", "TRAINING_KEYS", "RunSpec"]

#: The largest seed of a command or sweep cell (numpy takes any seed >= 0, torch's generators none past 2^63;
#: 32 bits, as most tools take, leaves room for the seeds derived from it).
MAX_SEED = 2**32 - 1
#: Rollouts of a training run's evaluations at most: they are played together on one vector environment, about
#: 7 kB each.
MAX_EVAL_ROLLOUTS = 100_000


def _positions(value: Any) -> tuple[tuple[float, float], ...]:
    return tuple((float(p[0]), float(p[1])) for p in value)


@dataclass(frozen=True)
class RunSpec:
    """Everything that decides a training run's numbers.

    The class attributes are the defaults (``RunSpec.eval_every`` is 5): the command line and the sweeps read
    them from here.

    Attributes
    ----------
    start, target : tuple of (x, y)
        Nominal start and target of each particle, mm.
    algo : str
        A name of :data:`~chladni_models.learning.ALGORITHMS`.
    config : dict
        Every field of the algorithm's configuration (JSON form, :func:`~chladni_models.learning.config_to_dict`).
    episodes : int
        Training episodes.
    seed : int
        Seeds the learner and the environment.
    tolerance_mm : float
        Arrival radius, mm.
    max_plays : int
        Plays per training episode.
    start_mode : str
        How training starts are drawn (:data:`~chladni_models.core.task.START_MODES`).
    eval_every, eval_rollouts, eval_max_plays : int
        The greedy evaluations during training: after every ``eval_every`` episodes (0: none), that many
        rollouts from the nominal start, of at most ``eval_max_plays`` plays.
    model_sha256 : str
        The plate model trained on.
    """

    start: tuple[tuple[float, float], ...]
    target: tuple[tuple[float, float], ...]
    algo: str = learning.DEFAULT_ALGORITHM
    config: Mapping[str, Any] = field(default_factory=dict)
    episodes: int = 0
    seed: int = 0
    tolerance_mm: float = TOLERANCE_MM
    max_plays: int = TRAIN_MAX_PLAYS
    start_mode: str = TRAIN_START_MODE
    eval_every: int = EVAL_EVERY
    eval_rollouts: int = EVAL_ROLLOUTS
    eval_max_plays: int = EVAL_MAX_PLAYS
    model_sha256: str = ""

    @classmethod
    def build(cls, start: Sequence[Sequence[float]], target: Sequence[Sequence[float]], *,
              algo: str = learning.DEFAULT_ALGORITHM, settings: Mapping[str, Any] | None = None,
              episodes: int | None = None, model_sha256: str = "", **options: Any) -> RunSpec:
        """A checked spec from what a user gives: ``settings`` override fields of the algorithm's configuration,
        ``episodes`` defaults to the algorithm's, ``options`` are the other fields.

        Raises
        ------
        ValueError
            An unknown algorithm, a number out of range, an unknown start mode (checked first), then an unknown
            setting or one out of its range (the message names it).
        """
        if algo not in learning.ALGORITHMS:
            raise ValueError(f"unknown algorithm {algo!r}; expected one of {', '.join(learning.ALGORITHMS)}")
        if episodes is None:
            episodes = learning.ALGORITHMS[algo].default_episodes
        spec = cls(start=_positions(start), target=_positions(target), algo=algo, episodes=episodes,
                   model_sha256=model_sha256, **options).check()
        config = learning.config_to_dict(learning.config_from_dict(algo, dict(settings or {})))
        return dataclasses.replace(spec, config=config)

    def check(self) -> RunSpec:
        """Raise ``ValueError`` for a field out of range; returns the spec."""
        for name, least in (("episodes", 1), ("max_plays", 1), ("eval_every", 0), ("eval_rollouts", 1),
                            ("eval_max_plays", 1)):
            if getattr(self, name) < least:
                raise ValueError(f"{name} must be at least {least}, got {getattr(self, name)}")
        if self.eval_rollouts > MAX_EVAL_ROLLOUTS:
            raise ValueError(f"eval_rollouts must be at most {MAX_EVAL_ROLLOUTS}, got {self.eval_rollouts}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be 0 to {MAX_SEED}, got {self.seed}")
        if self.start_mode not in START_MODES:
            raise ValueError(f"start_mode must be one of {', '.join(START_MODES)}, got {self.start_mode!r}")
        return self

    # -- the forms it is stored in
    def to_options(self) -> dict[str, Any]:
        """The JSON form of a run in progress (``training.json``'s ``options``), keys in :data:`OPTION_KEYS` order,
        as JSON gives it back (a resumed run compares its checkpoint's options with these)."""
        doc = {key: getattr(self, key) for key in OPTION_KEYS}
        doc["config"] = dict(self.config)
        doc["start"] = [list(p) for p in self.start]
        doc["target"] = [list(p) for p in self.target]
        return json.loads(json.dumps(doc))

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> RunSpec:
        """Inverse of :meth:`to_options`.

        Raises
        ------
        KeyError, TypeError, ValueError
            A missing key or a value of the wrong form (the caller names the file).
        """
        missing = [k for k in OPTION_KEYS if k not in options]
        if missing:
            raise KeyError(", ".join(missing))
        values = {k: options[k] for k in OPTION_KEYS}
        values["start"], values["target"] = _positions(values["start"]), _positions(values["target"])
        values["config"] = dict(values["config"])
        return cls(**values)

    def training(self) -> dict[str, Any]:
        """The ``training`` block of ``policy.json``: the fields that are neither the task nor the learner's."""
        return {key: getattr(self, key) for key in TRAINING_KEYS}

    @classmethod
    def from_policy(cls, doc: Mapping[str, Any]) -> RunSpec:
        """The spec of a finished run from its ``policy.json`` document (as :func:`~.folder.load_policy` returns
        it: any stored version translated to today's)."""
        task = Task.from_dict(doc["task"])
        start = task.target_mm if task.start_mm is None else task.start_mm
        digest = (doc.get("model") or {}).get("sha256") or ""
        return cls(start=_positions(start), target=_positions(task.target_mm), algo=doc["algo"],
                   config=dict(doc["config"]), episodes=int(doc["episodes"]), seed=int(doc.get("seed", 0)),
                   tolerance_mm=float(task.tolerance_mm), model_sha256=str(digest),
                   **{k: doc["training"][k] for k in TRAINING_KEYS})

    # -- what it stands for
    def task(self, plate_size_mm: tuple[float, float]) -> Task:
        """The task on a plate of ``plate_size_mm``: targets, tolerance and nominal start."""
        import numpy as np

        return Task(np.asarray(self.target, float), float(self.tolerance_mm), tuple(plate_size_mm),
                    np.asarray(self.start, float))

    def learner_config(self) -> Any:
        """The algorithm's configuration object."""
        return learning.config_from_dict(self.algo, dict(self.config))

    def replace(self, **changes: Any) -> RunSpec:
        """A copy with ``changes``, checked."""
        return dataclasses.replace(self, **changes).check()


#: Keys of a run's options, in the order ``training.json`` keeps them (everything that decides its numbers).
OPTION_KEYS = ("model_sha256", "algo", "config", "episodes", "seed", "start", "target", "tolerance_mm", "max_plays",
               "start_mode", "eval_every", "eval_rollouts", "eval_max_plays")
#: The fields in ``policy.json``'s ``training`` block.
TRAINING_KEYS = ("max_plays", "start_mode", "eval_every", "eval_rollouts", "eval_max_plays")
