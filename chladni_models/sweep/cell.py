"""One sweep cell on a worker: train into the cell's run folder, evaluate, return the cell's row.

A cell's folder ``OUT/cells/CELL`` holds the run folder ``run/`` (exactly what ``chladni train`` writes; while
training ``run.partial/`` with its checkpoints), ``evaluation.json`` (what ``chladni evaluate --out`` writes),
``attempts/`` (one small file per attempt: which process ran it, when) and ``cell.json``, the cell's row, written
last (atomically): a cell with a ``cell.json`` of status ``ok`` and its fingerprint is finished. A cell that
was interrupted (its worker lost, the sweep stopped) continues from its last checkpoint, on whichever worker
gets it: the numbers are those of an uninterrupted run (seeds decide, not the worker). Any error of the cell
is caught and recorded in its row (status ``failed`` and the error in one line): the other cells go on.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import atomic_path, json_safe, sha256_file

__all__ = ["run_cell"]

logger = logging.getLogger(__name__)

#: The cell's row, inside its folder (written last).
CELL_FILE = "cell.json"
#: The run folder of the cell's training, inside its folder.
RUN_FOLDER = "run"
#: The cell's evaluation (``chladni evaluate --out``), inside its folder.
EVALUATION_FILE = "evaluation.json"
#: One file per attempt at the cell, inside its folder.
ATTEMPTS_FOLDER = "attempts"


def write_cell_record(folder: str | os.PathLike[str], row: dict[str, Any]) -> None:
    """Write the cell's row as ``folder/cell.json`` (atomically)."""
    with atomic_path(Path(folder) / CELL_FILE) as tmp:
        tmp.write_text(json.dumps(json_safe(row), indent=1, sort_keys=True) + "\n")


def read_cell_record(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The row in ``folder/cell.json``, or None when there is none or it is unreadable (the cell is run again)."""
    path = Path(folder) / CELL_FILE
    try:
        row = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) else None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if isinstance(exc, InputError) else f"{type(exc).__name__}: {text}"


def _summary_columns(prefix: str, summary: dict[str, Any]) -> dict[str, Any]:
    keys = ("success_rate", "median_plays", "plays_q25", "plays_q75", "return_60", "lost_rate")
    out = {f"{prefix}{k}": summary.get(k, math.nan) for k in keys}
    low, high = summary.get("success_rate_ci95", (math.nan, math.nan))
    out[f"{prefix}success_low"], out[f"{prefix}success_high"] = low, high
    return out


def _train(spec: dict[str, Any], run_dir: Path) -> float:
    """Train the cell's run into ``run_dir`` (continuing an interrupted one); returns the seconds it took (0 when
    the run was already complete)."""
    from chladni_models.runs.folder import POLICY_FILE, partial_path
    from chladni_models.runs.training import interrupted_run, new_run, train_run

    if (run_dir / POLICY_FILE).is_file():
        # Complete (the run folder is swapped in whole); a RUN.partial beside it is what a worker lost between
        # the swap and its removal left behind.
        shutil.rmtree(partial_path(run_dir), ignore_errors=True)
        return 0.0
    t0 = time.perf_counter()
    training = spec["training"]
    if partial_path(run_dir).exists():
        run = interrupted_run(run_dir, model_path=spec["model_path"], checkpoint_every=training["checkpoint_every"])
    else:
        run = new_run(run_dir, spec["model_path"], spec["start"], spec["target"], algo=spec["algo"],
                      settings=spec["settings"], episodes=spec["episodes"], seed=spec["seed"],
                      tolerance_mm=spec["tolerance_mm"], max_plays=training["max_plays"],
                      start_mode=training["start_mode"], eval_every=training["eval_every"],
                      eval_rollouts=training["eval_rollouts"], eval_max_plays=training["eval_max_plays"],
                      checkpoint_every=training["checkpoint_every"])
    train_run(run, producer="chladni sweep")
    return time.perf_counter() - t0


def _curve(run_dir: Path) -> tuple[list[int], list[float], int]:
    """The greedy evaluations during training (episodes, success rates) and the transitions learnt from."""
    import pandas as pd

    from chladni_models.runs.folder import RunFolder

    log = pd.read_parquet(RunFolder(run_dir).log_file)
    evaluated = log[log["eval_success_rate"].notna()]
    return ([int(e) for e in evaluated["episode"]], [float(s) for s in evaluated["eval_success_rate"]],
            int(log["n_transitions"].iloc[-1]) if len(log) else 0)


def run_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Train and evaluate one cell; returns its row (also written to ``CELL/cell.json``).

    Parameters
    ----------
    spec : dict
        ``folder`` (the cell's folder), ``model_path`` (its plate model, absolute), ``model_sha256``,
        ``fingerprint``, ``submitted_unix`` (when the driver submitted it) and the cell's parameters
        (:meth:`~chladni_models.sweep.Cell.parameters` and ``cell``, its id).

    Returns
    -------
    dict
        The row: the parameters, ``status`` (``ok`` or ``failed``), ``error``, the metrics of the evaluation,
        the learning curve, timings and provenance (sha256 of the model, the weights and the evaluation).
    """
    from chladni_models.runs.evaluation import read_evaluation
    from chladni_models.runs.training import evaluate_into

    folder = Path(spec["folder"])
    done = read_cell_record(folder)
    if done is not None and done.get("status") == "ok" and done.get("fingerprint") == spec["fingerprint"]:
        return done  # finished by a worker that was lost before its result arrived: not run twice
    started = time.time()
    t0 = time.perf_counter()
    c0 = time.process_time()
    worker = f"{socket.gethostname()}:{os.getpid()}"
    attempts = folder / ATTEMPTS_FOLDER
    attempts.mkdir(parents=True, exist_ok=True)
    (attempts / f"{started:.6f}-{os.getpid()}.json").write_text(json.dumps({"worker": worker, "pid": os.getpid(),
                                                                             "started_unix": started}))
    row: dict[str, Any] = {"cell": spec["cell"], "fingerprint": spec["fingerprint"], "status": "failed",
                           "error": "", "model_sha256": spec["model_sha256"], "worker": worker,
                           "attempts": len(list(attempts.iterdir())), "started_unix": started,
                           "queued_s": max(0.0, started - spec.get("submitted_unix", started))}
    row.update({k: spec[k] for k in ("plate", "task", "algo", "setting", "episodes", "seed", "tolerance_mm")})
    row.update({"settings_json": json.dumps(spec["settings"], sort_keys=True), "n_particles": len(spec["target"]),
                "start_json": json.dumps(spec["start"]), "target_json": json.dumps(spec["target"])})
    run_dir = folder / RUN_FOLDER
    evaluation_path = folder / EVALUATION_FILE
    try:
        row["train_s"] = _train(spec, run_dir)
        t1 = time.perf_counter()
        ev = spec["evaluation"]
        evaluate_into(run_dir, spec["model_path"], evaluation_path, rollouts=ev["rollouts"],
                      max_plays=ev["max_plays"], seed=ev["seed"], baselines=ev["baselines"], dp_grid=ev["dp_grid"])
        row["evaluate_s"] = time.perf_counter() - t1
        doc = read_evaluation(evaluation_path)
        row.update(_summary_columns("", doc))
        row["successes"] = round(doc["success_rate"] * doc["rollouts"])
        row["rollouts"] = int(doc["rollouts"])
        for name in ("random", "greedy", "dp"):
            base = doc["baselines"].get(name, {})
            row[f"{name}_success_rate"] = base.get("success_rate", math.nan)
            row[f"{name}_median_plays"] = base.get("median_plays", math.nan)
        row["median_plays_over_dp"] = doc.get("median_plays_over_dp", math.nan)
        row["curve_episodes"], row["curve_success"], row["transitions"] = _curve(run_dir)
        row["policy_sha256"] = sha256_file(run_dir / "policy.pt")
        row["evaluation_sha256"] = sha256_file(evaluation_path)
        row["status"] = "ok"
    except Exception as exc:  # a cell's failure is recorded in its row; the others go on
        row["error"] = _one_line(exc)
        logger.info("cell %s failed: %s", spec["cell"], row["error"])
    row["finished_unix"] = time.time()
    row["cell_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.process_time() - c0  # below cell_s when the worker waits for a core
    write_cell_record(folder, row)
    return row
