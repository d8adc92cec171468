"""Evaluation of a training run: the learnt policy's greedy rollouts beside the model-based reference controllers.

:func:`evaluate_run` rolls the policy saved in a run folder (``chladni train``) out on a simulation of a plate
model, through the Gymnasium environment (the learner again sees only the environment), and the random, greedy
and DP controllers (which know the model) on the same task, each from the task's start. The result
(:class:`RunEvaluation`) is what ``chladni evaluate`` prints and writes as JSON and what the report shows;
:func:`read_evaluation` reads that JSON back (checked), :func:`evaluation_frame` gives it as one row per
controller, and :func:`export_csv` writes it, or a table of rollouts (trajectories, a learning log), as CSV.
Success rates come with their 95 % Wilson score interval (:func:`wilson_interval`). Deterministic for a seed.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import atomic_path, check_output_file, read_parquet_table
from chladni_models.core.task import EVAL_MAX_PLAYS, EpisodeSummary
from chladni_models.plates.model import PlateModel
from chladni_models.simulation.controllers import CONTROLLERS, make_controller
from chladni_models.simulation.rollout import check_rollout_memory, rollout
from chladni_models.simulation.simulator import Simulator, load_model

#: Rollouts of the policy played together by :func:`evaluate_run` (a batch of its progress bar).
EVAL_COPIES = 10

__all__ = [
    "BASELINES",
    "EVALUATION_ROLLOUTS",
    "EVALUATION_SEED",
    "RunEvaluation",
    "evaluate_run",
    "evaluation_frame",
    "export_csv",
    "read_evaluation",
    "wilson_interval",
]

logger = logging.getLogger(__name__)

#: Reference controllers evaluated by default.
BASELINES = CONTROLLERS
#: Rollouts of each controller and the evaluation seed by default (``chladni evaluate``, ``report``, ``simulate``).
EVALUATION_ROLLOUTS = 100
EVALUATION_SEED = 0
#: Keys of every summary in an evaluation document (those of :class:`~chladni_models.core.task.EpisodeSummary`).
_SUMMARY_KEYS = tuple(f.name for f in dataclasses.fields(EpisodeSummary))
#: Keys of evaluation documents written before plays were called plays, and their names today.
_LEGACY_KEYS = {"median_steps": "median_plays", "steps_q25": "plays_q25", "steps_q75": "plays_q75",
                "mean_steps": "mean_plays", "max_steps": "max_plays", "median_steps_over_dp": "median_plays_over_dp"}
#: What an evaluation was made of: the plate model simulated and the policy evaluated (absent before 2026-12-25).
_IDENTITY_KEYS = ("model_sha256", "model_name", "policy_sha256")
#: Keys of the task and the run at the top of an evaluation document.
_RUN_KEYS = ("algo", "episodes", "train_seed", "start_mm", "target_mm", "tolerance_mm", "max_plays", "seed")


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate: ``(low, high)`` fractions, ``(0, 1)`` without trials.

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 % or 100 % (20 successes of 20
    give 0.84-1.00 at 95 %).

    Parameters
    ----------
    successes, trials : int
        Successes among trials.
    confidence : float
        Coverage of the interval.
    """
    if trials <= 0:
        return (0.0, 1.0)
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z / denominator * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials))
    # At 0 and n successes the interval ends exactly at 0 and 1 (rounding would leave 1e-18 and 0.9999...).
    low = 0.0 if successes <= 0 else max(0.0, centre - half)
    high = 1.0 if successes >= trials else min(1.0, centre + half)
    return (low, high)


def _summary_dict(summary: EpisodeSummary | Mapping[str, Any]) -> dict[str, Any]:
    """A summary as a document: its keys, then ``success_rate_ci95`` (the 95 % Wilson interval, fractions)."""
    out = dict(summary.as_dict() if isinstance(summary, EpisodeSummary) else summary)
    n = int(out["rollouts"])
    out["success_rate_ci95"] = list(wilson_interval(round(float(out["success_rate"]) * n), n))
    return out


@dataclass(frozen=True)
class RunEvaluation:
    """The evaluation of a training run.

    Attributes
    ----------
    algo : str
        The run's algorithm; ``episodes`` its training episodes, ``train_seed`` its training seed.
    start_mm, target_mm : array (P, 2)
        The task's start and targets, mm; ``tolerance_mm`` its arrival radius.
    max_plays : int
        Plays per rollout at most; ``seed`` the evaluation seed.
    policy : EpisodeSummary
        The learnt policy's rollouts.
    baselines : dict of str to EpisodeSummary
        Each reference controller's rollouts (DP only for one particle).
    dp_grid : int, optional
        Nodes per axis of the DP lattice (when the DP controller was evaluated).
    model_sha256 : str, optional
        The plate model simulated (:meth:`~chladni_models.plates.model.PlateModel.fingerprint`); ``model_name``
        its file name (None for a model given in memory).
    policy_sha256 : str, optional
        The sha256 of the run's ``policy.pt``: which policy was evaluated.
    """

    algo: str
    episodes: int
    train_seed: int
    start_mm: np.ndarray
    target_mm: np.ndarray
    tolerance_mm: float
    max_plays: int
    seed: int
    policy: EpisodeSummary
    baselines: dict[str, EpisodeSummary] = field(default_factory=dict)
    dp_grid: int | None = None
    model_sha256: str | None = None
    model_name: str | None = None
    policy_sha256: str | None = None

    @property
    def median_plays_over_dp(self) -> float:
        """The policy's median plays over the DP controller's (NaN without a DP baseline or an arrival)."""
        dp = self.baselines.get("dp")
        if dp is None or not (math.isfinite(dp.median_plays) and dp.median_plays > 0):
            return math.nan
        return self.policy.median_plays / dp.median_plays

    def as_dict(self) -> dict[str, Any]:
        """The JSON document of ``chladni evaluate``: the task and the policy's summary at the top level, the
        controllers' summaries under ``baselines``, each summary with ``success_rate_ci95`` (the 95 % Wilson
        interval), ``dp_grid`` when DP was evaluated, ``median_plays_over_dp`` when it is defined, and what it
        was made of: ``model_sha256``, ``model_name`` and ``policy_sha256``."""
        out: dict[str, Any] = {"algo": self.algo, "episodes": self.episodes, "train_seed": self.train_seed,
                               "model_sha256": self.model_sha256, "model_name": self.model_name,
                               "policy_sha256": self.policy_sha256,
                               "start_mm": np.asarray(self.start_mm).tolist(),
                               "target_mm": np.asarray(self.target_mm).tolist(), "tolerance_mm": self.tolerance_mm,
                               "max_plays": self.max_plays, "seed": self.seed, **_summary_dict(self.policy),
                               "baselines": {k: _summary_dict(v) for k, v in self.baselines.items()}}
        if self.dp_grid is not None:
            out["dp_grid"] = self.dp_grid
        ratio = self.median_plays_over_dp
        if math.isfinite(ratio):
            out["median_plays_over_dp"] = ratio
        return out


class _Status:
    """A one-line status of a job of ``total`` steps: ``NAME: what is being done [2/4 done, 00:07]`` (tqdm, on a
    terminal only, quiet when piped). ``status(text)`` names the current step, ``status.done()`` counts one."""

    def __init__(self, name: str, total: int, progress: bool) -> None:
        from chladni_models.core.progress import progress_bar

        self.name = name
        self.bar = progress_bar(total=total, disable=None if progress else True, leave=False,
                        bar_format="{desc} [{n_fmt}/{total_fmt} done, {elapsed}]")

    def __call__(self, text: str) -> None:
        self.bar.set_description_str(f"{self.name}: {text}")

    def done(self) -> None:
        self.bar.update()

    def close(self) -> None:
        self.bar.close()


def evaluate_run(run_dir: str | os.PathLike[str], model: PlateModel | str | os.PathLike[str], *,
                 rollouts: int = EVALUATION_ROLLOUTS, max_plays: int = EVAL_MAX_PLAYS, seed: int = EVALUATION_SEED,
                 baselines: Sequence[str] = BASELINES, dp_grid: int | None = None,
                 progress: bool = False, controllers: Mapping[str, Any] | None = None) -> RunEvaluation:
    """Evaluate the policy in ``run_dir`` and the reference ``baselines`` on a simulation of ``model``.

    The defaults here are those of ``chladni evaluate`` and of the report's own evaluation.

    Parameters
    ----------
    run_dir : path-like
        Output folder of ``chladni train`` (``policy.json`` + ``policy.pt``).
    model : PlateModel or path
        The plate model to simulate (and that the controllers know).
    rollouts : int
        Rollouts per policy and controller, each from the task's start.
    max_plays : int
        Plays per rollout at most.
    seed : int
        Seeds the policy's rollouts (reset seeds ``seed, seed+1, ...``) and each controller's own streams.
    baselines : sequence of {"random", "greedy", "dp"}
        Reference controllers; ``"dp"`` is skipped (with a warning) for several particles.
    dp_grid : int, optional
        DP lattice nodes per axis (default: :class:`~chladni_models.simulation.dp.DPController`'s).
    progress : bool
        On a terminal, a status line naming the policy or controller being rolled out, with its bars (quiet
        when stderr is not a terminal).
    controllers : mapping of str to controller, optional
        Controllers already built for this model and task, by name (e.g. a DP controller the caller also
        draws), used instead of building them again; they must be what ``make_controller`` would build.

    Raises
    ------
    InputError
        An unreadable run folder or plate model, or a model whose notes differ from the policy's.
    """
    import gymnasium
    import torch

    from chladni_models.core.episodes import EvaluationResult, evaluate
    from chladni_models.core.progress import progress_bar
    from chladni_models.runs.folder import RunFolder
    from chladni_models.simulation import env as _plate_env  # noqa: F401  (registers the environment)

    if rollouts < 1 or max_plays < 1:
        raise ValueError(f"rollouts and max_plays must be at least 1, got {rollouts} and {max_plays}")
    unknown = [b for b in baselines if b not in CONTROLLERS]
    if unknown:
        raise ValueError(f"unknown controller(s) {', '.join(unknown)}; choose from {', '.join(CONTROLLERS)}")
    torch.set_num_threads(1)
    folder = RunFolder(run_dir)
    learner, doc, task = folder.learner, folder.doc, folder.task
    plate = load_model(model)
    start, target, tolerance = task.start_mm, task.target_mm, task.tolerance_mm
    if plate.n_notes != learner.n_notes:
        raise InputError(None if isinstance(model, PlateModel) else model,
                         f"has {plate.n_notes} notes but the policy plays {learner.n_notes}")
    if baselines:  # all of a controller's rollouts are played together: checked before the policy's are played
        check_rollout_memory(rollouts, max_plays, len(target))
    # The policy's rollouts are played EVAL_COPIES at a time on a vector env (one simulator call per play, the
    # numbers of one rollout at a time: core.episodes.evaluate), a batch at a time to show progress.
    env = gymnasium.make_vec("chladni/PlateManipulation-v0", num_envs=min(EVAL_COPIES, rollouts),
                             vectorization_mode="vector_entry_point", model=plate, start=start.tolist(),
                             target=target.tolist(), tolerance_mm=tolerance, start_mode="fixed",
                             max_episode_steps=max_plays)
    names = list(baselines)
    if "dp" in names and len(target) != 1:
        logger.warning("dp moves one particle: skipped for %d particles", len(target))
        names.remove("dp")
    status = _Status("evaluate", 1 + len(names), progress)
    try:
        status(f"{rollouts} rollouts of the policy ({doc['algo']}, {doc['episodes']} episodes)")
        def act(xy: np.ndarray) -> int:
            return learner.act(xy, explore=False)

        # Batch by batch (reset seeds seed, seed+1, ...: the same rollouts as one call). A policy that remembers
        # its episode (plan's greedy policy) starts each afresh and chooses the notes of a batch's rollouts at once.
        begin = getattr(learner, "begin_rollout", None)
        batch_policy = getattr(learner, "act_rollouts", None)
        parts = []
        with progress_bar(total=rollouts, desc="policy", unit="rollout", leave=False,
                  disable=None if progress else True) as bar:
            for first in range(0, rollouts, env.num_envs):
                n = min(env.num_envs, rollouts - first)
                parts.append(evaluate(env, act, learner.task, n, max_plays, seed + first, on_reset=begin,
                                      batch_policy=batch_policy))
                bar.update(n)
        env.close()
        policy = EvaluationResult.concatenate(parts)
        status.done()
        summaries: dict[str, EpisodeSummary] = {}
        used_grid = None
        given = dict(controllers or {})
        for k, name in enumerate(baselines):
            if name not in names:
                continue
            if name in given:
                controller = given[name]
            else:
                status("solving for the DP optimum (value iteration)" if name == "dp"
                       else f"building the {name} controller")
                options = {"grid": dp_grid} if name == "dp" and dp_grid is not None else {}
                if name == "dp":
                    options["progress"] = progress
                controller = make_controller(name, plate, target, tolerance_mm=tolerance, **options)
            if name == "dp":
                used_grid = int(controller.grid)
            status(f"{rollouts} rollouts of the {name} controller")
            sim_seed, ctrl_seed = np.random.SeedSequence([seed, k]).spawn(2)
            simulator = Simulator(plate, seed=np.random.default_rng(sim_seed))
            res = rollout(simulator, controller, np.broadcast_to(start, (rollouts, *start.shape)).copy(), target,
                          tolerance, max_plays, rng=np.random.default_rng(ctrl_seed), progress=progress)
            summaries[name] = res.summary()
            status.done()
    finally:
        status.close()
    return RunEvaluation(algo=doc["algo"], episodes=doc["episodes"], train_seed=doc["seed"], start_mm=start,
                         target_mm=target, tolerance_mm=tolerance, max_plays=max_plays, seed=seed,
                         policy=policy.summary(), baselines=summaries, dp_grid=used_grid,
                         model_sha256=plate.fingerprint(),
                         model_name=None if isinstance(model, PlateModel) else Path(model).name,
                         policy_sha256=folder.weights_sha256)


# ---------------------------------------------------------------------------------------------- reading, tables
def _number(value: Any, key: str, path: Path) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(path, f"'{key}' must be a number, got {value!r}")
    return float(value)


def _read_summary(raw: Any, where: str, path: Path) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise InputError(path, f"{where} must be a JSON object")
    summary = {_LEGACY_KEYS.get(k, k): v for k, v in raw.items()}
    missing = [k for k in _SUMMARY_KEYS if k not in summary]
    if missing:
        raise InputError(path, f"{where} lacks {', '.join(missing)}: not an evaluation of chladni evaluate")
    for key in _SUMMARY_KEYS:
        summary[key] = _number(summary[key], key, path)
    summary["rollouts"] = int(summary["rollouts"])
    summary["max_plays"] = int(summary["max_plays"])
    if summary["rollouts"] < 1 or not 0 <= summary["success_rate"] <= 1:
        raise InputError(path, f"{where}: rollouts must be at least 1 and success_rate within 0-1")
    return {**{k: summary[k] for k in _SUMMARY_KEYS}, "success_rate_ci95": _summary_dict(summary)["success_rate_ci95"]}


def read_evaluation(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check the JSON document of ``chladni evaluate --out``.

    Documents written before plays were called plays (``median_steps``, ...) are read with today's keys; every
    summary gets ``success_rate_ci95`` when it lacks one; ``null`` numbers become NaN.

    Returns
    -------
    dict
        The document as :meth:`RunEvaluation.as_dict` writes it.

    Raises
    ------
    InputError
        A missing, unreadable or non-JSON file, or a document that is no evaluation (a key missing or not a
        number); the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a folder, expected the JSON file of chladni evaluate --out")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(path, f"not a readable JSON evaluation ({reason})") from None
    if not isinstance(raw, dict):
        raise InputError(path, "not an evaluation of chladni evaluate (expected a JSON object)")
    raw = {_LEGACY_KEYS.get(k, k): v for k, v in raw.items()}
    missing = [k for k in (*_RUN_KEYS, "baselines") if k not in raw]
    if missing:
        raise InputError(path, f"not an evaluation of chladni evaluate (no {', '.join(missing)})")
    if not isinstance(raw["baselines"], dict) or not all(k in CONTROLLERS for k in raw["baselines"]):
        raise InputError(path, f"'baselines' must map controller names ({', '.join(CONTROLLERS)}) to summaries")
    doc: dict[str, Any] = {k: raw[k] for k in _RUN_KEYS}
    try:
        doc["start_mm"] = np.asarray(raw["start_mm"], float).reshape(-1, 2).tolist()
        doc["target_mm"] = np.asarray(raw["target_mm"], float).reshape(-1, 2).tolist()
        doc["tolerance_mm"] = float(raw["tolerance_mm"])
        doc["episodes"], doc["train_seed"], doc["seed"] = (int(raw[k]) for k in ("episodes", "train_seed", "seed"))
        doc["max_plays"] = int(raw["max_plays"])
    except (TypeError, ValueError):
        raise InputError(path, "start_mm, target_mm, tolerance_mm, episodes, seeds and max_plays must be "
                               "numbers") from None
    doc.update(_read_summary(raw, "the policy's summary", path))
    doc["baselines"] = {k: _read_summary(v, f"baselines.{k}", path) for k, v in raw["baselines"].items()}
    if raw.get("dp_grid") is not None:
        doc["dp_grid"] = int(raw["dp_grid"])
    for key in _IDENTITY_KEYS:
        value = raw.get(key)
        if value is not None and not isinstance(value, str):
            raise InputError(path, f"'{key}' must be a string, got {value!r}")
        doc[key] = value
    dp = doc["baselines"].get("dp")
    if dp is not None and math.isfinite(dp["median_plays"]) and dp["median_plays"] > 0:
        ratio = doc["median_plays"] / dp["median_plays"]
        if math.isfinite(ratio):
            doc["median_plays_over_dp"] = ratio
    return doc


def evaluation_frame(evaluation: RunEvaluation | Mapping[str, Any]) -> pd.DataFrame:
    """An evaluation as a table: one row per controller (``policy`` first, then the baselines).

    Columns: ``controller``, the summary keys (``rollouts``, ``success_rate``, ``median_plays``, ...,
    ``return_60`` in mm), ``success_ci95_low`` and ``success_ci95_high`` (the 95 % Wilson interval) and
    ``median_plays_over_dp`` (each controller's median plays over DP's; NaN without DP).
    """
    doc = evaluation.as_dict() if isinstance(evaluation, RunEvaluation) else dict(evaluation)
    rows = [("policy", doc), *doc.get("baselines", {}).items()]
    dp = doc.get("baselines", {}).get("dp")
    dp_plays = float(dp["median_plays"]) if dp is not None and dp.get("median_plays") is not None else math.nan
    records = []
    for name, summary in rows:
        s = _summary_dict({k: math.nan if summary.get(k) is None else summary[k] for k in _SUMMARY_KEYS})
        low, high = s.pop("success_rate_ci95")
        ratio = s["median_plays"] / dp_plays if dp_plays > 0 else math.nan
        records.append({"controller": name, **s, "success_ci95_low": low, "success_ci95_high": high,
                        "median_plays_over_dp": ratio})
    return pd.DataFrame.from_records(records)


def export_csv(source: str | os.PathLike[str], out: str | os.PathLike[str]) -> tuple[str, int]:
    """Write ``source`` as CSV (comma-separated, a header row, NaN as an empty field): an evaluation (the JSON of
    ``chladni evaluate --out``: :func:`evaluation_frame`) or a table of this package (Parquet: trajectories of
    ``chladni simulate --out``, a learning log, ...; its rows and columns as they are).

    Returns
    -------
    what : str
        What was exported (``"evaluation"`` or the table's kind, e.g. ``"trajectories"``).
    rows : int
        Rows written.

    Raises
    ------
    InputError
        An unreadable source, a table that lacks a column its metadata declares, or an output that cannot be
        written (checked before reading).
    """
    source = Path(source)
    check_output_file(out)
    if source.suffix.lower() == ".json":
        frame, what = evaluation_frame(read_evaluation(source)), "evaluation"
    else:
        frame, meta = read_parquet_table(source, what="table")
        what = str(meta.get("table") or ("plate_model" if "format_version" in meta else "table"))
        declared = meta.get("columns")
        missing = [c for c in declared if c not in frame.columns] if isinstance(declared, list) else []
        if missing:  # a damaged or hand-edited table: a CSV of it would be read as complete
            raise InputError(source, f"declares the column(s) {', '.join(map(str, missing))} of a {what} table but "
                                     "lacks them")
    with atomic_path(out) as tmp:
        frame.to_csv(tmp, index=False)
    logger.info("wrote %d rows of %s to %s", len(frame), what, out)
    return what, len(frame)
