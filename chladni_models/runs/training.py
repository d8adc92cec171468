"""Training runs into run folders and their evaluation: what ``chladni train`` and ``chladni evaluate`` do, as
library calls (a sweep cell calls the same functions).

A run is prepared, then trained:

- :func:`new_run` checks a fresh run's options before any work (the run folder can be written, no interrupted
  run waits there, the plate model reads, the positions lie on the plate) and returns a :class:`TrainingRun`;
- :func:`interrupted_run` reads the options of an interrupted run from ``RUN_DIR.partial/training.json`` (its
  own options decide its numbers) and returns a :class:`TrainingRun` that continues it;
- :func:`train_run` trains it in ``RUN_DIR.partial`` (options, a checkpoint every ``checkpoint_every``
  episodes), builds the finished run folder aside (``policy.json`` + ``policy.pt``, ``learning_log.parquet``,
  ``q_snapshots.pt``), swaps it in for ``RUN_DIR`` and removes ``RUN_DIR.partial``. A resumed run gives exactly
  the numbers of an uninterrupted one.

The environment is injectable: ``train_run(run, make_env=...)`` trains on the environments ``make_env`` builds
(e.g. a :class:`~chladni_models.simulation.env.PlateEnv` over a rig); by default both are simulations of the run's plate
model (:func:`simulated_envs`). :func:`evaluate_into` evaluates a run folder as ``chladni evaluate`` does and
writes the JSON document atomically.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from chladni_models import learning
from chladni_models.core.errors import InputError, InvalidParameterError
from chladni_models.core.fileio import (
    atomic_folder,
    atomic_path,
    check_output_folder,
    json_safe,
    provenance,
    sha256_file,
    write_parquet_table,
)
from chladni_models.core.tables import LEARNING_LOG
from chladni_models.core.task import Task
from chladni_models.plates.model import PlateModel
from chladni_models.runs.folder import (
    CHECKPOINT_EVERY,
    CHECKPOINT_FILE,
    LEARNING_LOG_FILE,
    POLICY_FILE,
    TRAINING_FILE,
    load_checkpoint,
    locate_model,
    model_record,
    partial_path,
    read_training,
    save_checkpoint,
    save_policy,
    save_snapshots,
    training_lock,
    write_training,
)
from chladni_models.runs.spec import OPTION_KEYS, RunSpec

__all__ = ["SNAPSHOT_EPISODES", "EnvFactory", "TrainingRun", "blas_threads", "check_positions", "evaluate_into",
           "interrupted_run", "new_run", "rig_envs", "run_summary", "simulated_envs", "train_run"]

logger = logging.getLogger(__name__)

#: Episodes after which the weights are kept in q_snapshots.pt (the paper's Fig. 4a and 5).
SNAPSHOT_EPISODES = (1, 5, 10, 20, 50, 100, 150, 200, 500, 1000, 2000, 5000)


class EnvFactory(Protocol):
    """Builds a run's environments: ``make_env(start_mode=..., max_plays=...)`` returns a Gymnasium environment of
    the run's task (its start, target and tolerance) with that start mode and play limit. Training asks for
    ``("box" or the run's start mode, max_plays)`` and for the greedy evaluations ``("fixed", eval_max_plays)``.
    A factory with the attribute ``vectorised`` True also takes ``num_envs=N`` and then returns a vector
    environment of N episodes (:class:`~chladni_models.simulation.env.PlateVectorEnv`), used for the evaluations."""

    def __call__(self, *, start_mode: str, max_plays: int) -> Any: ...


@dataclass
class TrainingRun:
    """A run ready to be trained by :func:`train_run` (built by :func:`new_run` or :func:`interrupted_run`).

    Attributes
    ----------
    out : Path
        The run folder (``RUN_DIR``); ``partial`` the folder it is trained in (``RUN_DIR.partial``).
    force : bool
        Whether an existing ``RUN_DIR`` is replaced (once the new run is complete).
    model : PlateModel
        The plate model (the default environments simulate it); ``model_path`` its file.
    options : dict
        Everything that decides the run's numbers, as ``training.json`` keeps it (:meth:`RunSpec.to_options`;
        :attr:`spec` is the same as a :class:`~chladni_models.runs.spec.RunSpec`).
    resumed : list of int
        Episodes after which the run was resumed so far (empty for a fresh run).
    checkpoint_every : int
        A checkpoint every this many episodes and after the last (0: none).
    resuming : bool
        Whether the run continues an interrupted one.
    saved_episode : int
        The episode of the last checkpoint on disk (updated while training; 0: none).
    stopped : bool
        Whether the training itself was interrupted (by a :class:`KeyboardInterrupt`).
    """

    out: Path
    partial: Path
    force: bool
    model: PlateModel
    model_path: Path
    options: dict[str, Any]
    resumed: list[int] = field(default_factory=list)
    checkpoint_every: int = CHECKPOINT_EVERY
    resuming: bool = False
    saved_episode: int = 0
    stopped: bool = False

    @property
    def spec(self) -> RunSpec:
        """The run's specification."""
        return RunSpec.from_options(self.options)


def blas_threads(limit: int) -> Any:
    """A context that runs BLAS on ``limit`` threads (threadpoolctl's), or does nothing without threadpoolctl.

    The learners' matrices are small (an RBF update is a few 200x200 products per note): OpenBLAS's threads only
    add hand-overs, and on the 2-core machine they made 200 episodes 2.5-6 times slower. One thread also makes
    the numbers independent of the core count: for several particles two threads sum in another order and the
    last bits differ (docs/benchmarks.md).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        logger.info("threadpoolctl is not installed: BLAS keeps its own thread count (training is slower)")
        return contextlib.nullcontext()
    return threadpool_limits(limits=limit, user_api="blas")


def check_positions(start: Sequence[Sequence[float]], target: Sequence[Sequence[float]],
                    model: PlateModel | None = None, names: tuple[str, str] = ("start", "target")) -> None:
    """Refuse a task whose start and target differ in length or (with ``model``) lie off its plate.

    Raises
    ------
    InputError
        Naming the positions by ``names`` (the command line's ``("--start", "--target")``).
    """
    if len(start) != len(target):
        raise InputError(None, f"{names[0]} has {len(start)} positions but {names[1]} has {len(target)}")
    if model is None:
        return
    width, height = model.plate_size_mm
    for name, pts in zip(names, (start, target), strict=True):
        if not np.all((np.asarray(pts) >= 0) & (np.asarray(pts) <= (width, height))):
            raise InputError(None, f"{name} positions must lie on the {width:g}x{height:g} mm plate")


def new_run(out: str | os.PathLike[str], model_path: str | os.PathLike[str],
            start: Sequence[Sequence[float]], target: Sequence[Sequence[float]], *,
            algo: str = RunSpec.algo, settings: Mapping[str, Any] | None = None,
            episodes: int | None = None, seed: int = RunSpec.seed, tolerance_mm: float = RunSpec.tolerance_mm,
            max_plays: int = RunSpec.max_plays, start_mode: str = RunSpec.start_mode,
            eval_every: int = RunSpec.eval_every, eval_rollouts: int = RunSpec.eval_rollouts,
            eval_max_plays: int = RunSpec.eval_max_plays, force: bool = False,
            checkpoint_every: int = CHECKPOINT_EVERY, model: PlateModel | None = None) -> TrainingRun:
    """Check a fresh run's options before any work; returns the run for :func:`train_run`. The options and their
    defaults are those of :class:`~chladni_models.runs.spec.RunSpec`.

    Parameters
    ----------
    out : path-like
        The run folder to build (refused when it exists, unless ``force``).
    model_path : path-like
        The plate model file the run is trained on (recorded with its sha256).
    start, target : sequence of (x, y)
        Start and target of each particle, mm.
    algo : str
        A name of :data:`~chladni_models.learning.ALGORITHMS`.
    settings : mapping, optional
        Fields of the algorithm's configuration to override (``chladni train --set``).
    episodes : int, optional
        Training episodes (default: the algorithm's).
    seed : int
    tolerance_mm : float
        Arrival radius, mm.
    max_plays : int
        Plays per training episode.
    start_mode : str
        Training starts (:data:`~chladni_models.core.task.START_MODES`).
    eval_every, eval_rollouts, eval_max_plays : int
        The greedy evaluations during training (see :func:`chladni_models.learning.train`).
    force : bool
        Replace an existing ``out`` once the new run is complete.
    checkpoint_every : int
        A checkpoint in ``RUN_DIR.partial`` every this many episodes and after the last (0: none).
    model : PlateModel, optional
        ``model_path`` already read (it is read otherwise).

    Raises
    ------
    InputError
        ``out`` cannot be built (a file, exists without ``force``, an interrupted run waits in
        ``RUN_DIR.partial``), an unknown setting, an unreadable model, positions off the plate.
    ValueError
        A number out of range (episodes < 1, eval_rollouts > :data:`~chladni_models.runs.spec.MAX_EVAL_ROLLOUTS`,
        a seed beyond :data:`~chladni_models.runs.spec.MAX_SEED`, ...).
    """
    out = check_output_folder(out, force=force)  # a mistyped out fails now, not after the training
    partial = partial_path(out)
    if partial.exists() and not partial.is_dir():
        raise InputError(partial, f"is a file where chladni train builds {out}: move it away")
    if partial.exists():
        raise InputError(partial, f"holds an interrupted run of {out}: continue it with chladni train --resume "
                                  f"{out}, or delete it to start over")
    episodes = learning.ALGORITHMS[algo].default_episodes if episodes is None else episodes
    if checkpoint_every < 0:
        raise ValueError(f"checkpoint_every must be at least 0, got {checkpoint_every}")
    spec = RunSpec(start=tuple(map(tuple, start)), target=tuple(map(tuple, target)), algo=algo, episodes=episodes,
                   seed=seed, tolerance_mm=tolerance_mm, max_plays=max_plays, start_mode=start_mode,
                   eval_every=eval_every, eval_rollouts=eval_rollouts, eval_max_plays=eval_max_plays).check()
    try:
        config = learning.config_from_dict(algo, dict(settings or {}))
    except (ValueError, TypeError) as exc:
        raise InputError(None, f"settings: {exc}") from None
    model_path = Path(model_path)
    model = PlateModel.read(model_path) if model is None else model
    check_positions(start, target, model)
    spec = dataclasses.replace(spec, config=learning.config_to_dict(config), model_sha256=sha256_file(model_path))
    return TrainingRun(out, partial, force, model, model_path, spec.to_options(), [], checkpoint_every)


def interrupted_run(out: str | os.PathLike[str], *, model_path: str | os.PathLike[str] | None = None,
                    force: bool = False, checkpoint_every: int = CHECKPOINT_EVERY,
                    check: Callable[[dict[str, Any], Path], None] | None = None) -> TrainingRun:
    """The interrupted run of ``out`` (its options from ``RUN_DIR.partial/training.json``), to be continued by
    :func:`train_run` from its last checkpoint.

    Parameters
    ----------
    out : path-like
        The run folder the interrupted run builds.
    model_path : path-like, optional
        The plate model, when not where the run recorded it (it must have the same sha256).
    force : bool
        Replace an existing ``out`` (the interrupted run's own ``force`` is kept as well).
    checkpoint_every : int
    check : callable, optional
        Called with the run's options and the path of ``training.json`` before anything else is checked (the
        command line refuses options that differ from the run's own); may raise :class:`InputError`.

    Raises
    ------
    InputError
        Nothing to resume, corrupt options, another or a missing plate model, a finished run beside the
        interrupted one (without ``force``).
    """
    out = Path(out)
    partial = partial_path(out)
    if not partial.is_dir():
        if partial.exists():
            raise InputError(partial, "is a file, not an interrupted run")
        finished = f" ({out} is a finished run)" if (out / POLICY_FILE).is_file() else ""
        raise InputError(out, f"nothing to resume: no interrupted run at {partial}{finished}")
    doc = read_training(partial)
    where = partial / TRAINING_FILE
    options = doc["options"]
    missing = [k for k in OPTION_KEYS if k not in options]
    if missing:
        raise InputError(where, f"corrupt run options (no {', '.join(missing)})")
    try:
        learning.config_from_dict(options["algo"], options["config"])
        if check is not None:
            check(options, where)
        if model_path is not None:
            model_path = Path(model_path)
            if not model_path.is_file():
                raise InputError(model_path, "no such file")
            if sha256_file(model_path) != options["model_sha256"]:
                raise InputError(where, f"a resumed run keeps its own options: --model {model_path} is not the "
                                        f"plate model the run was trained on (another sha256)")
        else:
            model_path = locate_model(doc["model"], partial, where)
        force = bool(doc.get("force")) or force
        resumed = [int(e) for e in doc.get("resumed_after_episodes", [])]
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(where, f"corrupt run options ({type(exc).__name__}: {exc})") from None
    if (out / POLICY_FILE).is_file() and not force:
        raise InputError(partial, f"is left over beside the finished run {out}: delete it, or give --force to "
                                  f"rebuild {out} from it")
    check_output_folder(out, force=force)  # still writable? (RUN_DIR may have appeared since the run started)
    return TrainingRun(out, partial, force, PlateModel.read(model_path), Path(model_path), options, resumed,
                       checkpoint_every, resuming=True)


def simulated_envs(model: PlateModel, options: Mapping[str, Any]) -> EnvFactory:
    """The default :class:`EnvFactory` of a run: simulations of ``model`` (``chladni/PlateManipulation-v0``) on the
    run's task."""
    import gymnasium

    from chladni_models.simulation import env as envs  # registers the environment

    def make_env(*, start_mode: str, max_plays: int, num_envs: int | None = None) -> Any:
        kwargs = {"model": model, "max_episode_steps": max_plays, "start_mode": start_mode,
                  "start": options["start"], "target": options["target"], "tolerance_mm": options["tolerance_mm"]}
        if num_envs is None:
            return gymnasium.make(envs.ENV_ID, **kwargs)
        # Episodes played together, one simulator call per play (the same numbers as one at a time).
        return gymnasium.make_vec(envs.ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)

    make_env.vectorised = True  # type: ignore[attr-defined]
    return make_env


def rig_envs(rig: Any, options: Mapping[str, Any]) -> EnvFactory:
    """An :class:`EnvFactory` of environments over ``rig`` (a :class:`~chladni_models.simulation.env.Rig`: a real
    plate's driver, or a virtual one) on the run's task: a :class:`~chladni_models.simulation.env.PlateEnv` with
    Gymnasium's play limit, as ``gymnasium.make`` builds it. Training and evaluations then play on the rig, one
    after the other."""
    from gymnasium.wrappers import TimeLimit

    from chladni_models.simulation.env import PlateEnv

    def make_env(*, start_mode: str, max_plays: int) -> Any:
        return TimeLimit(PlateEnv(rig=rig, start=options["start"], target=options["target"],
                                  tolerance_mm=options["tolerance_mm"], start_mode=start_mode),
                         max_episode_steps=max_plays)

    return make_env


def _log_frame(result: learning.TrainingResult) -> Any:
    import pandas as pd

    rows = []
    for rec in result.log:
        cp = result.checkpoints.get(rec.episode)
        rows.append({"episode": rec.episode, "return_mm": rec.return_, "plays": rec.plays,
                     "success": rec.success, "n_transitions": rec.n_transitions, "delta_q": rec.delta_q,
                     "epsilon": rec.epsilon,
                     "eval_success_rate": np.nan if cp is None else cp.success_rate,
                     "eval_return_60": np.nan if cp is None else cp.return_60,
                     "eval_median_plays": np.nan if cp is None else cp.median_plays})
    return pd.DataFrame(rows, columns=list(LEARNING_LOG.columns))


def train_run(run: TrainingRun, *, make_env: EnvFactory | None = None, progress: bool = False,
              announce: Callable[[str], None] | None = None,
              producer: str = "chladni train") -> learning.TrainingResult:
    """Train ``run`` in ``RUN_DIR.partial`` and swap the finished run folder in for ``RUN_DIR``.

    Parameters
    ----------
    run : TrainingRun
        From :func:`new_run` or :func:`interrupted_run`; ``run.saved_episode`` follows the checkpoints.
    make_env : EnvFactory, optional
        Builds the training and evaluation environments (default: :func:`simulated_envs` of the run's model).
    progress : bool
        A tqdm progress bar on stderr.
    announce : callable, optional
        Receives one line when a run is resumed (where it continues).
    producer : str
        The producer named in the run's provenance.

    Raises
    ------
    InputError
        Another process trains the run, a checkpoint that does not fit, a write that failed. A fresh run that
        failed before its first checkpoint leaves no ``RUN_DIR.partial``.
    KeyboardInterrupt
        Passed on; ``RUN_DIR.partial`` keeps the run up to ``run.saved_episode``.
    """
    import torch

    out, partial, options, model, model_path = run.out, run.partial, run.options, run.model, run.model_path
    if not run.resuming:
        partial.parent.mkdir(parents=True, exist_ok=True)
        try:
            partial.mkdir()
        except FileExistsError:
            raise InputError(partial, "is being created by another chladni train") from None
        except OSError as exc:
            raise InputError(partial, f"cannot write ({exc.strerror or exc})") from None
    try:
        with training_lock(partial):
            state = load_checkpoint(partial, options) if run.resuming else None
            if run.resuming:
                run.resumed.append(0 if state is None else state.episode)
            record = model_record(model_path, partial, options["model_sha256"])
            write_training(partial, {"run": out.name, "model": record, "options": options, "force": run.force,
                                     "checkpoint_every": run.checkpoint_every,
                                     "resumed_after_episodes": run.resumed})
            if run.resuming and announce is not None:
                done = "no checkpoint yet: training from the first episode" if state is None else (
                    f"continuing after episode {state.episode} of {options['episodes']}")
                announce(f"{out}: resuming {partial} ({done})")
            algo, episodes, seed = options["algo"], options["episodes"], options["seed"]
            env_kwargs = {"start": options["start"], "target": options["target"],
                          "tolerance_mm": options["tolerance_mm"]}
            config = learning.config_from_dict(algo, options["config"])
            torch.set_num_threads(1)  # tiny networks: threads only add overhead and make timings erratic
            make_env = simulated_envs(model, options) if make_env is None else make_env
            env = make_env(start_mode=options["start_mode"], max_plays=options["max_plays"])
            if getattr(make_env, "vectorised", False) and options["eval_rollouts"] > 1:
                # The evaluations' rollouts on a vector environment: the same results, several times faster.
                eval_env = make_env(start_mode="fixed", max_plays=options["eval_max_plays"],
                                    num_envs=options["eval_rollouts"])
            else:
                eval_env = make_env(start_mode="fixed", max_plays=options["eval_max_plays"])
            task = Task.from_env(env, options["target"], options["tolerance_mm"], start_mm=options["start"])
            run.saved_episode = 0 if state is None else state.episode

            def checkpoint(st: learning.TrainingState) -> None:
                save_checkpoint(partial, st, options)
                run.saved_episode = st.episode

            try:
                with blas_threads(1):
                    result = learning.train(env, task, config, episodes, seed, max_plays=options["max_plays"],
                                            eval_env=eval_env, eval_every=options["eval_every"],
                                            eval_rollouts=options["eval_rollouts"],
                                            eval_max_plays=options["eval_max_plays"],
                                            snapshot_episodes=SNAPSHOT_EPISODES, progress=progress,
                                            checkpoint_every=run.checkpoint_every, on_checkpoint=checkpoint,
                                            resume=state)
            except KeyboardInterrupt:
                run.stopped = True
                raise
            except InvalidParameterError as exc:  # settings that do not fit the task (too large a network)
                raise InputError(None, f"the {algo} configuration: {exc}") from None
            except learning.TrainingStateError as exc:  # a checkpoint that does not fit this learner or task
                raise InputError(partial / CHECKPOINT_FILE, f"cannot resume from it ({exc})") from None

            frame = _log_frame(result)
            model_abs = str(Path(model_path).resolve())
            parameters = {"model": model_abs, "algo": algo, "config": options["config"], "episodes": episodes,
                          "max_plays": options["max_plays"], "start_mode": options["start_mode"],
                          "eval_every": options["eval_every"], "eval_rollouts": options["eval_rollouts"],
                          "eval_max_plays": options["eval_max_plays"], "seed": seed, **env_kwargs}
            if run.resumed:
                parameters["resumed_after_episodes"] = run.resumed
            prov = provenance(producer, parameters, [model_abs], [model.provenance])
            with atomic_folder(out, force=run.force) as tmp:
                write_parquet_table(frame, tmp / LEARNING_LOG_FILE,
                                    {"table": LEARNING_LOG.name, "columns": list(LEARNING_LOG.columns),
                                     "provenance": prov})
                save_snapshots(tmp, result.q_snapshots)
                checkpoints = {str(k): v.as_dict() for k, v in result.checkpoints.items()}
                save_policy(tmp, result.learner, spec=run.spec,
                            model=model_record(model_path, out, options["model_sha256"]), provenance=prov,
                            extra={"checkpoints": checkpoints}, notes=model.notes)
            shutil.rmtree(partial, ignore_errors=True)
    except InputError:
        # A fresh run that failed (a full disk, say) before its first checkpoint has nothing worth resuming.
        if not run.resuming and not (partial / CHECKPOINT_FILE).exists():
            shutil.rmtree(partial, ignore_errors=True)
        raise
    return result


def run_summary(run: TrainingRun, result: learning.TrainingResult) -> str:
    """The line ``chladni train`` prints for a finished run: episodes, transitions, the last greedy evaluation."""
    options = run.options
    summary = f"{run.out}: {options['algo']}, {options['episodes']} episodes, {len(result.learner.data)} transitions"
    if result.checkpoints:
        last = result.checkpoints[max(result.checkpoints)]
        summary += (f"; greedy evaluation ({options['eval_rollouts']} rollouts): success {last.success_rate:.0%}, "
                    f"median plays {last.median_plays:.0f}, return over 60 plays {last.return_60:.1f} mm")
    else:
        summary += "; no greedy evaluation (--eval-every 0)"
    return summary


def evaluate_into(run_dir: str | os.PathLike[str], model: PlateModel | str | os.PathLike[str],
                  out: str | os.PathLike[str] | None = None, **options: Any) -> Any:
    """Evaluate the run in ``run_dir`` as ``chladni evaluate`` does and, with ``out``, write its JSON document there
    (atomically); returns the :class:`~chladni_models.runs.evaluation.RunEvaluation`.

    ``options`` are those of :func:`chladni_models.runs.evaluation.evaluate_run` (rollouts, max_plays, seed, baselines,
    dp_grid, progress).
    """
    from chladni_models.runs.evaluation import evaluate_run

    evaluation = evaluate_run(run_dir, model, **options)
    if out is not None:
        with atomic_path(out) as tmp:
            tmp.write_text(json.dumps(json_safe(evaluation.as_dict()), indent=2) + "\n")
    return evaluation
