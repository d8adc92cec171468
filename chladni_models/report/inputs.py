"""What the report reads, read and checked before anything is written, and the conventions its parts share
(the paper, the divergence rule, the episodes shown, the controllers' names and styles)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import read_parquet_table, sha256_file
from chladni_models.plates.model import PlateModel

__all__ = ["DIVERGENCE_FACTOR", "PAPER"]

#: The lab's paper, after which the figures are numbered.
PAPER = ("K. Latifi, A. Kopitca and Q. Zhou, \u201cModel-free control for dynamic-field acoustic manipulation "
         "using reinforcement learning\u201d, IEEE Access 8, 20597\u201320606 (2020)")
#: Training counts as diverged when delta_Q is not finite or exceeds this many plate diagonals (mm): Q estimates
#: a return of progress in mm, which no play sequence of a training episode comes near.
DIVERGENCE_FACTOR = 1000.0
#: Episodes whose snapshots the Q maps show (the paper's Fig. 4a), and the trajectories (Fig. 5).
Q_MAP_EPISODES = (10, 50, 100, 150, 200)
TRAJECTORY_EPISODES = (10, 50, 200)
#: Colours: the learnt policy, and each reference controller (the same in every figure).
POLICY_COLOUR = "tab:blue"
CONTROLLER_STYLE = {"random": {"color": "0.55", "ls": "-."}, "greedy": {"color": "tab:orange", "ls": "--"},
                    "dp": {"color": "black", "ls": ":"}}
CONTROLLER_NAMES = {"random": "random", "greedy": "greedy", "dp": "DP optimum"}
CONTROLLER_WHAT = {"random": "a uniformly random note each play",
                   "greedy": "the note whose mean move brings the particles closest to their targets (knows the "
                             "model's mean field)",
                   "dp": "the optimum for the model: minimum expected plays by value iteration (knows the whole "
                         "model, noise included; one particle)"}


@dataclass
class Inputs:
    """Everything the report reads, read and checked before anything is written."""

    run_dir: Path
    learner: Any
    doc: dict[str, Any]
    model: PlateModel
    model_path: Path | None
    log: pd.DataFrame
    snapshots: dict[int, Any]
    truth: PlateModel | None = None
    truth_path: Path | None = None
    evaluation: dict[str, Any] | None = None
    evaluation_path: Path | None = None
    note: int | None = None
    eval_rollouts: int = 10
    hashes: dict[str, str] = field(default_factory=dict)

    @property
    def n_particles(self) -> int:
        return int(self.learner.task.n_particles)


def _read_model(value: PlateModel | str | os.PathLike[str]) -> tuple[PlateModel, Path | None]:
    if isinstance(value, PlateModel):
        return value, None
    return PlateModel.read(value), Path(value)


def _read_log(run_dir: Path) -> pd.DataFrame:
    from chladni_models.runs.folder import LEARNING_LOG_FILE

    path = run_dir / LEARNING_LOG_FILE
    log, _ = read_parquet_table(path, required=["episode", "delta_q"], what="learning log")
    # Logs written before plays were called plays.
    log = log.rename(columns={"steps": "plays", "eval_median_steps": "eval_median_plays"})
    for col in ("n_transitions", "eval_success_rate", "eval_return_60", "eval_median_plays"):
        if col not in log.columns:
            log[col] = np.nan
    if log.empty:
        raise InputError(path, "learning log has no episodes")
    return log.sort_values("episode").reset_index(drop=True)


def _read_snapshots(run_dir: Path) -> dict[int, Any]:
    import torch

    from chladni_models.runs.folder import SNAPSHOTS_FILE

    path = run_dir / SNAPSHOTS_FILE
    if not path.exists():
        return {}
    try:
        snapshots = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError... on a damaged file
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(path, f"unreadable Q snapshots ({reason})") from None
    if not isinstance(snapshots, dict):
        raise InputError(path, "Q snapshots must map episodes to weights")
    return {int(k): v for k, v in snapshots.items()}


def _check_evaluation(evaluation: Mapping[str, Any], doc: Mapping[str, Any], source: Path | None,
                      plate: PlateModel, plate_name: str, policy_sha256: str) -> None:
    """Refuse an evaluation of another run (algorithm, episodes, training seed or task differ), of another policy
    (its ``policy_sha256``), on another plate model than the report's (its ``model_sha256``), or one that does
    not say which plate and policy it was made on."""
    from chladni_models.core.task import Task

    if not evaluation.get("model_sha256") or not evaluation.get("policy_sha256"):
        raise InputError(source, "does not record the plate model and policy it was made on (an evaluation "
                                 "written before 2026-12-25): evaluate the run again with chladni evaluate")
    if evaluation["policy_sha256"] != policy_sha256:
        raise InputError(source, "is the evaluation of another policy (its policy_sha256 is not that of the run "
                                 "folder's policy.pt)")
    if evaluation["model_sha256"] != plate.fingerprint():
        raise InputError(source, f"was made on another plate model ({evaluation.get('model_name') or 'unnamed'}) "
                                 f"than the report's {plate_name}: give that model with --model, or evaluate "
                                 "again on this one")

    task = Task.from_dict(doc["task"])
    mine = {"algo": doc["algo"], "episodes": int(doc["episodes"]), "train_seed": int(doc.get("seed", 0)),
            "start_mm": np.asarray(task.start_mm, float).reshape(-1, 2).tolist(),
            "target_mm": np.asarray(task.target_mm, float).reshape(-1, 2).tolist(),
            "tolerance_mm": float(task.tolerance_mm)}
    for key, value in mine.items():
        theirs = evaluation.get(key)
        same = (np.allclose(np.asarray(theirs, float), value) if key.endswith("_mm") and theirs is not None
                and np.shape(theirs) == np.shape(value) else theirs == value)
        if not same:
            raise InputError(source, f"is the evaluation of another run: {key} {theirs} there, {value} in the run "
                                     "folder's policy.json")


def read_inputs(run_dir: str | os.PathLike[str], model: Any, truth: Any, evaluation: Any,
                 note: int | str | None) -> Inputs:
    from chladni_models.core.notes import parse_note
    from chladni_models.runs.evaluation import RunEvaluation, read_evaluation
    from chladni_models.runs.folder import RunFolder

    run_dir = Path(run_dir)
    folder = RunFolder(run_dir)
    learner, doc = folder.load()
    plate, model_path = _read_model(model if model is not None else folder.model_path())
    if plate.n_notes != learner.n_notes:
        raise InputError(model_path, f"has {plate.n_notes} notes but the policy plays {learner.n_notes}")
    inputs = Inputs(run_dir, learner, doc, plate, model_path, _read_log(run_dir), _read_snapshots(run_dir))
    if truth is not None:
        inputs.truth, inputs.truth_path = _read_model(truth)
        if inputs.truth.n_notes != plate.n_notes:
            raise InputError(inputs.truth_path, f"has {inputs.truth.n_notes} notes, the plate model {plate.n_notes}")
    if isinstance(evaluation, RunEvaluation):
        inputs.evaluation = evaluation.as_dict()
    elif isinstance(evaluation, Mapping):
        inputs.evaluation = dict(evaluation)
    elif evaluation is not None:
        inputs.evaluation_path = Path(evaluation)
        inputs.evaluation = read_evaluation(evaluation)
    if inputs.evaluation is not None:
        _check_evaluation(inputs.evaluation, doc, inputs.evaluation_path, plate,
                          model_path.name if model_path is not None else "plate model",
                          folder.weights_sha256)
    if note is not None:
        try:
            inputs.note = parse_note(note, plate.notes)
        except InputError as exc:
            raise InputError(None, f"--note: {exc.problem} (the note of the Q maps)") from None
    params = doc.get("provenance", {}).get("parameters", {})
    inputs.eval_rollouts = int(params.get("eval_rollouts", 10) or 10)
    for name, path in (("model", model_path), ("truth", inputs.truth_path), ("evaluation", inputs.evaluation_path),
                       ("policy", run_dir / "policy.json")):
        if path is not None:
            inputs.hashes[name] = sha256_file(path)
    return inputs


def divergence(log: pd.DataFrame, plate_size_mm: tuple[float, float]) -> dict[str, Any] | None:
    """Where training diverged (first episode with a delta_Q not finite or above the limit), or None."""
    limit = DIVERGENCE_FACTOR * math.hypot(*plate_size_mm)
    dq = log["delta_q"].to_numpy(float)
    bad = ~np.isfinite(dq) | (dq > limit)
    if not bad.any():
        return None
    first = int(np.flatnonzero(bad)[0])
    finite = dq[np.isfinite(dq)]
    return {"episode": int(log["episode"].iloc[first]), "delta_q": float(dq[first]),
            "max_delta_q": float(finite.max()) if finite.size else math.nan, "limit": limit,
            "non_finite": bool((~np.isfinite(dq)).any())}
