"""Run folders: a trained policy (``RUN_DIR/policy.json`` + ``policy.pt``, the learning log, the Q snapshots)
and a run in progress (``RUN_DIR.partial/``: its options and its last checkpoint).

:class:`RunFolder` is how every reader (evaluation, report, control, sweeps, benchmarks) opens a finished run: it
owns the file names and hands out the learner, the :class:`~chladni_models.core.task.Task`, the
:class:`~chladni_models.runs.spec.RunSpec` it was trained with and its plate model.

``policy.json`` holds everything needed to rebuild the learner without the training data: ``format``,
``version`` (4), ``algo`` (a name of :data:`chladni_models.learning.ALGORITHMS`), ``config`` (the fields of that
algorithm's configuration dataclass), ``task`` (targets, tolerance, plate size, nominal start), ``n_notes``,
``seed``, ``episodes``, ``training`` (the rest of the run's spec: play limit, start mode, evaluations;
:meth:`RunSpec.training`), ``model`` (the plate model as ``{"path": relative to the run folder, "absolute": ...,
"sha256": ...}``), ``weights`` (file name and sha256 of the torch state dict) and ``provenance``.
:func:`run_model_path` finds the model from the run folder, wherever the command runs. See docs/learning.md.

Older versions are still read, translated to version 4 (:func:`load_policy`). Versions 1-3 kept the training
environment's keyword arguments in ``env`` (the task a second time, the model, the play limit and start mode).
Version 3 stored ``env.model`` as the record above; version 2 as typed (relative to the folder ``chladni train``
ran in). Version 1 (written before the learners were split into :mod:`chladni_models.learning`): its ``algo
"nfq"`` with ``config["network"]`` ``"auto"`` or ``"rbf"`` is ``nfq`` today, ``"mlp"`` is ``nfq-mlp`` (the
configuration keeps the fields the algorithm has; the weights are the same), ``nfq-paper`` is unchanged.

A run in progress lives in ``RUN_DIR.partial`` (:func:`partial_path`, beside ``RUN_DIR``; a fixed name, so an
interrupted run can be found and resumed): ``training.json`` (the options that decide the run's numbers, the
plate model) and ``checkpoint.pt`` (a :class:`~chladni_models.learning.TrainingState`, replaced atomically every
few episodes). ``chladni train`` builds the finished run folder aside, swaps it in for ``RUN_DIR`` and then
removes ``RUN_DIR.partial``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import os
import pickle
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import atomic_path, sha256_file
from chladni_models.core.notes import played_notes
from chladni_models.core.task import EVAL_EVERY, EVAL_MAX_PLAYS, EVAL_ROLLOUTS, TRAIN_MAX_PLAYS, TRAIN_START_MODE, Task
from chladni_models.learning import ALGORITHMS, Learner, TrainingState, config_from_dict, config_to_dict, make_learner
from chladni_models.runs.spec import RunSpec

__all__ = [
    "CHECKPOINT_EVERY",
    "CHECKPOINT_FILE",
    "LEARNING_LOG_FILE",
    "PARTIAL_SUFFIX",
    "POLICY_FILE",
    "POLICY_VERSION",
    "SNAPSHOTS_FILE",
    "TRAINING_FILE",
    "WEIGHTS_FILE",
    "RunFolder",
    "load_checkpoint",
    "load_policy",
    "locate_model",
    "model_record",
    "partial_path",
    "read_training",
    "run_model_path",
    "save_checkpoint",
    "save_policy",
    "save_snapshots",
    "training_lock",
    "write_training",
]

logger = logging.getLogger(__name__)

#: The policy's JSON description inside a run folder.
POLICY_FILE = "policy.json"
#: The torch state dict of the policy's networks inside a run folder.
WEIGHTS_FILE = "policy.pt"
#: The weights after selected episodes (episode -> state dict) inside a run folder, for the report's Q maps.
SNAPSHOTS_FILE = "q_snapshots.pt"
#: The learning log (one row per episode, ``chladni_models.core.tables.LEARNING_LOG``) inside a run folder.
LEARNING_LOG_FILE = "learning_log.parquet"
#: Version of ``policy.json`` written by :func:`save_policy` (:func:`load_policy` reads 1 to 4).
POLICY_VERSION = 4
#: Suffix of the folder a run is trained in, beside the run folder: ``RUN_DIR.partial``.
PARTIAL_SUFFIX = ".partial"
#: The options of a run in progress, inside ``RUN_DIR.partial``.
TRAINING_FILE = "training.json"
#: The last checkpoint of a run in progress, inside ``RUN_DIR.partial``.
CHECKPOINT_FILE = "checkpoint.pt"
#: Episodes between two checkpoints of ``chladni train`` unless ``--checkpoint-every`` says otherwise.
CHECKPOINT_EVERY = 50

_LOCK_FILE = ".lock"
_TRAINING_FORMAT = "chladni-train-run"
_CHECKPOINT_FORMAT = "chladni-train-checkpoint"
_READ_VERSIONS = (1, 2, 3, 4)

# Version 1's "nfq" configuration held the fields of both of today's nfq and nfq-mlp. Of the fields an
# algorithm no longer has, those listed here changed what it did: a version-1 run can be read as that
# algorithm only with this value (the rbf network refused gamma != 0). The others were never read by it.
_V1_DROPPED_REQUIRED = {"nfq": {"gamma": 0.0}}
# Version 1's config["network"] -> today's algorithm.
_V1_NETWORKS = {"auto": "nfq", "rbf": "nfq", "mlp": "nfq-mlp"}
# Errors of torch.load and load_state_dict on a file that is not what it should be (corrupt, truncated, foreign).
_UNREADABLE = (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, RuntimeError, KeyError, OSError, ValueError,
               TypeError, AttributeError, IndexError)


def _save_torch(data: Any, path: Path) -> None:
    """``torch.save`` to ``path`` atomically, the same bytes for the same data: torch names the archive inside
    the file after the file, and the temporary file's name is random, so the data is serialised in memory first
    (its archive is then always called "archive")."""
    buffer = io.BytesIO()
    torch.save(data, buffer)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())


def _first_line(exc: BaseException) -> str:
    """An exception in one short line (torch's unpickling errors run to paragraphs)."""
    text = (str(exc).strip().splitlines() or [""])[0]
    return f"{type(exc).__name__}: {text[:200]}"


# ---------------------------------------------------------------------------------------------- the plate model
def model_record(model: str | os.PathLike[str], home: str | os.PathLike[str],
                 sha256: str | None = None) -> dict[str, str]:
    """How a run folder names its plate model: ``path`` relative to ``home`` (the run folder), ``absolute`` (the
    fallback when the two are moved apart) and ``sha256`` (computed unless given)."""
    model, home = Path(model).resolve(), Path(home).resolve()
    try:
        relative = os.path.relpath(model, home)
    except ValueError:  # another drive (Windows): there is no relative path
        relative = str(model)
    return {"path": relative, "absolute": str(model), "sha256": sha256 or sha256_file(model)}


def locate_model(record: dict[str, Any], home: str | os.PathLike[str] | None,
                 where: str | os.PathLike[str]) -> Path:
    """The plate model named by ``record`` (see :func:`model_record`), as it was when the record was made.

    Parameters
    ----------
    record : dict
        ``path`` (relative to ``home``, or to the current folder when ``home`` is None), optional ``absolute``
        (tried next) and ``sha256`` (checked when present).
    home : path-like or None
        The folder ``path`` is relative to.
    where : path-like
        The file that holds the record: the errors name it.

    Raises
    ------
    InputError
        Neither path is a file, or none of those found has the recorded sha256.
    """
    relative, absolute, digest = record.get("path"), record.get("absolute"), record.get("sha256")
    candidates = []
    if relative:
        candidates.append(Path(relative) if home is None else Path(home) / relative)
    if absolute:
        candidates.append(Path(absolute))
    name = relative or absolute
    if not candidates:
        raise InputError(where, "names no plate model")
    whence = " (relative to the folder chladni train ran in)" if home is None else ""
    unique = {os.path.abspath(c): c for c in reversed(candidates)}   # one file named twice is looked at once
    found = [c for c in reversed(unique.values()) if c.is_file()]
    if not found:
        also = f" (nor at {absolute})" if relative and absolute and len(unique) > 1 else ""
        raise InputError(where, f"names the plate model {name}{whence}, which is missing{also}")
    if not digest:
        return found[0]
    now = []
    for candidate in found:
        try:
            now.append(sha256_file(candidate))
        except OSError as exc:
            raise InputError(candidate, f"cannot read ({exc.strerror or exc})") from None
        if now[-1] == digest:
            return candidate
    raise InputError(where, f"names the plate model {name}{whence}, which has changed since training (sha256 "
                            f"{digest[:16]}... then, {now[0][:16]}... now)")


def _stored_model_record(doc: dict[str, Any]) -> dict[str, Any] | None:
    """The model record of a policy document as stored (versions 3 and 4: a record; 1 and 2: the path as typed,
    its sha256 from the provenance), with ``relative_to`` ``"run"`` or ``"cwd"``; None when it names none."""
    if isinstance(doc.get("model"), dict):                    # version 4, or translated by load_policy
        return {"relative_to": "run", **doc["model"]}
    env = doc.get("env")
    model = env.get("model") if isinstance(env, dict) else None
    if isinstance(model, dict):
        return {**model, "relative_to": "run"}
    if not model:
        return None
    sources = (doc.get("provenance") or {}).get("sources") or []
    digest = next((s.get("sha256") for s in sources if isinstance(s, dict) and s.get("path") == str(model)), None)
    return {"path": str(model), "absolute": None, "sha256": digest, "relative_to": "cwd"}


def run_model_path(run_dir: str | os.PathLike[str], doc: dict[str, Any]) -> Path:
    """The plate model the run in ``run_dir`` was trained on, found from the run folder and checked.

    Parameters
    ----------
    run_dir : path-like
        The run folder.
    doc : dict
        Its ``policy.json`` document, as :func:`load_policy` returns it or as stored.

    Raises
    ------
    InputError
        Naming ``RUN_DIR/policy.json``: it names no model, the model is missing ("names the plate model
        ../plate.parquet, which is missing") or has changed since training (another sha256).
    """
    run_dir = Path(run_dir)
    where = run_dir / POLICY_FILE
    record = _stored_model_record(doc) if isinstance(doc, dict) else None
    if record is None:
        raise InputError(where, "names no plate model")
    return locate_model(record, run_dir if record.get("relative_to") == "run" else None, where)


# ---------------------------------------------------------------------------------------------- policy files
def save_policy(run_dir: str | os.PathLike[str], learner: Learner, *, spec: RunSpec,
                model: str | os.PathLike[str] | dict[str, Any] | None, provenance: dict[str, Any],
                extra: dict[str, Any] | None = None, home: str | os.PathLike[str] | None = None,
                notes: Any = None) -> Path:
    """Write the learner's weights and description into ``run_dir`` (atomically); returns the JSON path.

    Parameters
    ----------
    run_dir : path-like
        Where to write (created when missing).
    learner : Learner
    spec : RunSpec
        What the run was trained with (its seed, episodes and ``training`` block are stored).
    model : path-like, dict or None
        The plate model: a path is stored as :func:`model_record` relative to ``home``; a record as it is; None
        for a policy trained on no model file (a rig, a plate built in memory).
    provenance : dict
    extra : dict, optional
        More top-level keys (``chladni train``: the evaluation ``checkpoints``).
    notes : DataFrame, optional
        The note table the policy plays (its ``name``, ``frequency_hz`` and ``duration_ms`` are stored as
        ``notes``: a rig that plays other notes is refused, :func:`~chladni_models.core.notes.check_same_notes`).
    home : path-like, optional
        The folder the run will live in, that the model path is stored relative to (default ``run_dir``; the
        CLI writes into a temporary folder beside it).
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if model is None or isinstance(model, dict):
        record = None if model is None else dict(model)
    else:
        record = model_record(model, run_dir if home is None else home, spec.model_sha256 or None)
    weights = run_dir / WEIGHTS_FILE
    _save_torch(learner.state_dict(), weights)
    doc = {"format": "chladni-nfq-policy", "version": POLICY_VERSION, "algo": learner.algo,
           "config": config_to_dict(learner.config), "task": learner.task.to_dict(), "n_notes": learner.n_notes,
           "seed": int(spec.seed), "episodes": int(spec.episodes), "training": spec.training(), "model": record,
           "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(weights)},
           **({} if notes is None else {"notes": played_notes(notes)}), **(extra or {}),
           "provenance": provenance}
    path = run_dir / POLICY_FILE
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    return path


def save_snapshots(run_dir: str | os.PathLike[str], snapshots: dict[int, dict[str, torch.Tensor]]) -> Path:
    """Write the weights after selected episodes, ``run_dir/q_snapshots.pt`` (atomically); returns its path."""
    path = Path(run_dir) / SNAPSHOTS_FILE
    _save_torch(snapshots, path)
    return path


def _version_1_config(path: Path, algo: str, values: dict[str, Any]) -> tuple[str, Any]:
    """Today's algorithm and configuration of a version-1 ``algo`` and ``config``.

    Raises
    ------
    InputError
        An unknown network, or a field the algorithm no longer has set to a value that changed its behaviour.
    """
    if algo != "nfq":
        return algo, config_from_dict(algo, values)
    values = dict(values)
    network = values.pop("network", "auto")
    name = _V1_NETWORKS.get(network)
    if name is None:
        raise InputError(path, f"version-1 policy with unknown network {network!r}")
    known = {f.name for f in dataclasses.fields(ALGORITHMS[name].config_class)}
    dropped = {k: v for k, v in values.items() if k not in known}
    for key, required in _V1_DROPPED_REQUIRED.get(name, {}).items():
        if key in dropped and dropped[key] != required:
            raise InputError(path, f"version-1 policy: {name} has no setting {key} (only {key}={required!r}); "
                                   f"this run has {key}={dropped[key]!r}")
    if dropped:
        logger.debug("%s: version-1 settings %s do not apply to %s", path, ", ".join(sorted(dropped)), name)
    return name, config_from_dict(name, {k: v for k, v in values.items() if k in known})


def _translated(path: Path, doc: dict[str, Any]) -> dict[str, Any]:
    """A version 1-3 document as version 4: ``training`` and ``model`` from its ``env`` (the task it also held is
    ``task``), the evaluation settings from its provenance (or today's defaults, which were those then)."""
    env = doc["env"]
    if not isinstance(env, dict):
        raise InputError(path, "corrupt policy description (env is not an object)")
    missing = [k for k in ("start", "target", "tolerance_mm") if k not in env]  # what evaluations rebuilt
    if missing:
        raise InputError(path, f"corrupt policy description (env has no {', '.join(missing)})")
    parameters = (doc.get("provenance") or {}).get("parameters") or {}
    training = {"max_plays": int(env.get("max_episode_steps", env.get("max_plays", TRAIN_MAX_PLAYS))),
                "start_mode": str(env.get("start_mode", TRAIN_START_MODE)),
                "eval_every": int(parameters.get("eval_every", EVAL_EVERY)),
                "eval_rollouts": int(parameters.get("eval_rollouts", EVAL_ROLLOUTS)),
                "eval_max_plays": int(parameters.get("eval_max_plays", EVAL_MAX_PLAYS))}
    record = _stored_model_record(doc)
    out = {k: v for k, v in doc.items() if k != "env"}
    return {**out, "version": POLICY_VERSION, "training": training, "model": record}


def load_policy(run_dir: str | os.PathLike[str]) -> tuple[Learner, dict[str, Any]]:
    """The learner saved in ``run_dir`` (weights restored) and its ``policy.json`` document.

    The document is returned translated to version 4 (a version-1 ``algo`` and ``config`` as today's; the
    ``env`` of versions 1-3 as ``training`` and ``model``), ``model`` the stored record with ``relative_to``
    (``"run"``: relative to the run folder; ``"cwd"``: versions 1 and 2, as typed); :func:`run_model_path`
    finds and checks it. :class:`RunFolder` wraps this for readers.

    Raises
    ------
    InputError
        When the folder, its JSON or its weights are missing, corrupt or inconsistent (the message names the
        file), or a version-1 run cannot be expressed with today's algorithms.
    """
    run_dir = Path(run_dir)
    path = run_dir / POLICY_FILE
    if not run_dir.is_dir():
        raise InputError(run_dir, "no such run folder")
    if not path.exists():
        raise InputError(run_dir, f"not a training run (no {POLICY_FILE})")
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict):
            raise InputError(path, "corrupt policy description (not a JSON object)")
        version = doc.get("version")
        if version == 1:
            algo, config = _version_1_config(path, doc["algo"], doc["config"])
            doc = {**doc, "algo": algo, "config": config_to_dict(config)}
        elif version in _READ_VERSIONS:
            config = config_from_dict(doc["algo"], doc["config"])
        else:
            raise InputError(path, f"unsupported policy version {version!r} (this version reads "
                                   f"{', '.join(map(str, _READ_VERSIONS))})")
        task = Task.from_dict(doc["task"])
        n_notes = int(doc["n_notes"])
        weights = run_dir / doc["weights"]["file"]
        if version == POLICY_VERSION:
            if not isinstance(doc["training"], dict):
                raise InputError(path, "corrupt policy description (training is not an object)")
            if doc.get("model") is not None and not isinstance(doc["model"], dict):
                raise InputError(path, "corrupt policy description (model is not an object)")
            doc = {**doc, "model": _stored_model_record(doc)}
        else:
            doc = _translated(path, doc)
        RunSpec.from_policy(doc).check()
    except InputError:
        raise
    except KeyError as exc:
        raise InputError(path, f"corrupt policy description (no {exc})") from None
    except (ValueError, TypeError, AttributeError) as exc:
        raise InputError(path, f"corrupt policy description ({exc})") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    if not weights.is_file():
        raise InputError(weights, "policy weights missing")
    if sha256_file(weights) != doc["weights"].get("sha256"):
        raise InputError(weights, f"policy weights do not match the checksum in {POLICY_FILE}")
    learner = make_learner(task, n_notes, config, int(doc.get("seed", 0)))
    try:
        learner.load_state_dict(torch.load(weights, weights_only=True))
    except _UNREADABLE as exc:
        raise InputError(weights, f"unreadable policy weights ({_first_line(exc)})") from None
    return learner, doc


class RunFolder:
    """A finished run folder, read through one object: its files, its policy, its task, its spec, its model.

    Parameters
    ----------
    path : path-like
        The run folder (``chladni train --out``).

    Attributes
    ----------
    path : Path
    policy_file, weights_file, log_file, snapshots_file : Path
        Its files (:data:`POLICY_FILE`, :data:`WEIGHTS_FILE`, :data:`LEARNING_LOG_FILE`, :data:`SNAPSHOTS_FILE`).

    The policy is read on first use (:meth:`load`); an unreadable folder raises
    :class:`~chladni_models.core.errors.InputError` naming the file.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.policy_file = self.path / POLICY_FILE
        self.weights_file = self.path / WEIGHTS_FILE
        self.log_file = self.path / LEARNING_LOG_FILE
        self.snapshots_file = self.path / SNAPSHOTS_FILE
        self._loaded: tuple[Learner, dict[str, Any]] | None = None

    def __repr__(self) -> str:
        return f"RunFolder({str(self.path)!r})"

    def load(self) -> tuple[Learner, dict[str, Any]]:
        """The learner (weights restored) and the ``policy.json`` document (:func:`load_policy`), read once."""
        if self._loaded is None:
            self._loaded = load_policy(self.path)
        return self._loaded

    @property
    def learner(self) -> Learner:
        """The trained learner."""
        return self.load()[0]

    @property
    def doc(self) -> dict[str, Any]:
        """The ``policy.json`` document, translated to today's version."""
        return self.load()[1]

    @property
    def weights_sha256(self) -> str:
        """The sha256 of ``policy.pt``: as ``policy.json`` records it, which :meth:`load` checked the file against."""
        return str(self.doc["weights"]["sha256"])

    @property
    def task(self) -> Task:
        """The task the policy was trained for: targets, tolerance, plate size, nominal start."""
        return self.learner.task

    @property
    def spec(self) -> RunSpec:
        """What the run was trained with."""
        return RunSpec.from_policy(self.doc)

    def model_path(self) -> Path:
        """The plate model the run was trained on, found from the run folder and checked (:func:`run_model_path`)."""
        return run_model_path(self.path, self.doc)

    def model_name(self) -> str:
        """The plate model as the run folder names it (its stored path), for messages."""
        record = self.doc.get("model") or {}
        return str(record.get("path") or record.get("absolute") or "?")


# ---------------------------------------------------------------------------------------------- runs in progress
def partial_path(run_dir: str | os.PathLike[str]) -> Path:
    """The folder a run is trained in: ``RUN_DIR.partial`` beside ``RUN_DIR``.

    Raises
    ------
    InputError
        ``run_dir`` has no name of its own (``.``, ``..``, ``/``).
    """
    run_dir = Path(run_dir)
    if run_dir.name in ("", ".", ".."):
        raise InputError(run_dir, "give the run folder a name (the run is trained in NAME.partial beside it)")
    return run_dir.with_name(run_dir.name + PARTIAL_SUFFIX)


@contextlib.contextmanager
def training_lock(partial: str | os.PathLike[str]) -> Iterator[None]:
    """Hold the lock of the run in progress in ``partial`` for the body: a second ``chladni train`` on the same
    run is refused instead of interleaving checkpoints.

    Raises
    ------
    InputError
        Another process holds the lock, or the lock file cannot be written.
    """
    partial = Path(partial)
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform: the exclusive mkdir of a new run still guards it
        fcntl = None
    try:
        handle = open(partial / _LOCK_FILE, "a")  # held open (and locked) for the whole body
    except OSError as exc:
        raise InputError(partial, f"cannot write ({exc.strerror or exc})") from None
    with handle:
        if fcntl is not None:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise InputError(partial, "is being trained by another chladni train (it holds the lock)") from None
        yield


def write_training(partial: str | os.PathLike[str], doc: dict[str, Any]) -> Path:
    """Write the options of the run in progress, ``partial/training.json`` (atomically); returns its path.

    ``doc`` holds ``model`` (a :func:`model_record` relative to ``partial``), ``options`` (everything that
    decides the run's numbers), and the command's other settings; ``format`` and ``version`` are added.
    """
    path = Path(partial) / TRAINING_FILE
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps({"format": _TRAINING_FORMAT, "version": 1, **doc}, indent=2) + "\n")
    return path


def read_training(partial: str | os.PathLike[str]) -> dict[str, Any]:
    """The document written by :func:`write_training`.

    Raises
    ------
    InputError
        No such file, unreadable or not a run's options.
    """
    path = Path(partial) / TRAINING_FILE
    if not path.is_file():
        raise InputError(partial, f"not a chladni train run in progress (no {TRAINING_FILE})")
    try:
        doc = json.loads(path.read_text())
    except ValueError as exc:
        raise InputError(path, f"corrupt run options ({exc})") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != _TRAINING_FORMAT or doc.get("version") != 1:
        raise InputError(path, "not the options of a chladni train run (unknown format or version)")
    if not isinstance(doc.get("options"), dict) or not isinstance(doc.get("model"), dict):
        raise InputError(path, "corrupt run options (no options or model)")
    return doc


def save_checkpoint(partial: str | os.PathLike[str], state: TrainingState, options: dict[str, Any]) -> Path:
    """Replace the checkpoint of the run in progress, ``partial/checkpoint.pt``, atomically (an interrupt while
    writing leaves the previous one); ``options`` (the run's, see :func:`write_training`) is kept with it so
    that it is resumed only by the same run. Returns its path."""
    path = Path(partial) / CHECKPOINT_FILE
    # Serialised in memory first: a full disk is then an OSError of the file write (one line naming the file),
    # not torch's multi-line RuntimeError from inside its archive writer.
    _save_torch({"format": _CHECKPOINT_FORMAT, "version": 1, "options": options, "state": state.to_dict()}, path)
    return path


def load_checkpoint(partial: str | os.PathLike[str], options: dict[str, Any]) -> TrainingState | None:
    """The last checkpoint of the run in progress in ``partial``, or None when it has none yet.

    Raises
    ------
    InputError
        The checkpoint is unreadable, or was saved by a run with other ``options``.
    """
    path = Path(partial) / CHECKPOINT_FILE
    if not path.exists():
        return None
    try:
        data = torch.load(path, weights_only=True)
    except _UNREADABLE as exc:
        raise InputError(path, f"unreadable checkpoint ({_first_line(exc)})") from None
    if not isinstance(data, dict) or data.get("format") != _CHECKPOINT_FORMAT or data.get("version") != 1:
        raise InputError(path, "not a chladni train checkpoint")
    if data.get("options") != options:
        raise InputError(path, f"was saved by a run with other options than {TRAINING_FILE} holds")
    try:
        return TrainingState.from_dict(data["state"])
    except (KeyError, ValueError) as exc:
        raise InputError(path, f"corrupt checkpoint ({exc})") from None
