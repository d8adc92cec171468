"""Helpers shared by the stage modules: argument types and output."""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import sys
from typing import Any

from chladni_models.core.fileio import json_safe


def disk_size(path: Any) -> str:
    """What a written file or folder takes on disk, for the line that says where it is: ``"181 MB"``."""
    from pathlib import Path

    root = Path(path)
    files = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file()] if root.is_dir() else []
    size = sum(p.stat().st_size for p in files)
    return f"{size / 1e6:.0f} MB" if size >= 1e6 else f"{size / 1e3:.0f} kB"


def show_progress(args: Any) -> bool:
    """Whether a command shows its progress: unless ``-q`` (a bar on a terminal, a line every 15 s in a log:
    :func:`chladni_models.core.progress.progress_bar`)."""
    return not getattr(args, "quiet", False)


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def random_seed(text: str) -> int:
    """argparse type: a random seed, a whole number 0 to :data:`chladni_models.runs.training.MAX_SEED`."""
    from chladni_models.runs.spec import MAX_SEED

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be 0 to {MAX_SEED} (2^32 - 1), got {text}")
    return value


def positions(text: str) -> list[tuple[float, float]]:
    """argparse type: ``"x,y[;x,y...]"`` in mm, every value finite."""
    points = []
    for part in text.replace(" ", "").split(";"):
        if not part:
            continue
        values = part.split(",")
        try:
            x, y = (float(v) for v in values)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected x,y[;x,y...] in mm, got {text!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise argparse.ArgumentTypeError(f"positions must be finite, got {text!r}")
        points.append((x, y))
    if not points:
        raise argparse.ArgumentTypeError(f"expected x,y[;x,y...] in mm, got {text!r}")
    return points


def plate_size(text: str) -> tuple[float, float]:
    """argparse type: ``W`` or ``W,H`` in mm, both positive."""
    parts = text.split(",")
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected W or W,H in mm, got {text!r}")
    values = [positive_float(p) for p in parts]
    return (values[0], values[-1])


def default_of(function: Any, parameter: str) -> Any:
    """The default of ``parameter`` in the signature of ``function`` (or a class's ``__init__``): the one source of
    a CLI option's default when the library call it configures declares it."""
    return inspect.signature(function).parameters[parameter].default


def print_json(data: Any) -> None:
    """Print ``data`` as indented JSON (NaN written as null) on stdout."""
    json.dump(json_safe(data), sys.stdout, indent=2, sort_keys=False)
    sys.stdout.write("\n")


def write_json(path: str, data: Any) -> None:
    """Write ``data`` as :func:`print_json` prints it to the file ``path``, atomically."""
    from chladni_models.core.fileio import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(json_safe(data), indent=2, sort_keys=False) + "\n")


# ---------------------------------------------------------------------------------------------- fit options
def span_value(text: str) -> float | str:
    """argparse type: ``auto`` or a fraction in (0, 1]."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a fraction in (0, 1], got {text!r}") from None
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"span must be in (0, 1], got {text}")
    return value


#: Worker processes of every command that takes --jobs (track, fit, fit-video) unless it says otherwise: the
#: machine's cores (the library's own default is one process). Results do not depend on it: seeds decide.
JOBS = os.cpu_count() or 1
#: Worker processes at most (--jobs, --workers): more than a few per core only shares the cores, and each worker
#: is a process of its own (a mistyped 100000 would start that many).
MAX_JOBS = 8 * JOBS


def check_workers(option: str, value: int | None) -> None:
    """A number of worker processes (``--jobs``, ``--workers``) must be 1 to :data:`MAX_JOBS` (None: not given)."""
    from chladni_models.core.errors import InputError

    if value is not None and not 1 <= value <= MAX_JOBS:
        raise InputError(None, f"{option}: must be 1-{MAX_JOBS} (8 per core of this machine), got {value}")


def add_jobs_argument(parser: argparse.ArgumentParser) -> None:
    """``--jobs N``: worker processes, default :data:`JOBS` (the machine's cores), at most :data:`MAX_JOBS`
    (:func:`check_workers`)."""
    parser.add_argument("--jobs", type=int, default=JOBS,
                        help=f"worker processes, 1-{MAX_JOBS} (default: {JOBS}, the cores of this machine)")


def add_fit_arguments(parser: argparse.ArgumentParser, default_span: float | str | None = None) -> None:
    """Options shared by `chladni fit` and `chladni fit-video`; defaults are :class:`PlateFitter`'s (``span``:
    ``default_span`` when given)."""
    from chladni_models.fitting.fitter import PlateFitter
    from chladni_models.plates.model import MAX_GRID

    span = default_of(PlateFitter, "span") if default_span is None else default_span
    degree, grid = default_of(PlateFitter, "degree"), default_of(PlateFitter, "grid")
    iterations, min_samples = default_of(PlateFitter, "iterations"), default_of(PlateFitter, "min_samples")
    parser.add_argument("--span", type=span_value, default=span, metavar="auto|FRACTION",
                        help="fraction of a note's samples in each local fit, or 'auto' to choose it per note "
                             f"by generalised cross-validation (default: {span})")
    parser.add_argument("--degree", type=int, choices=(1, 2), default=degree,
                        help=f"local polynomial degree (default: {degree})")
    parser.add_argument("--grid", type=int, default=grid, help=f"grid nodes per axis, 2-{MAX_GRID} (default: {grid}, "
                                                               "as the lab's MATLAB maps)")
    parser.add_argument("--iterations", type=int, default=iterations,
                        help=f"robustness (bisquare) iterations, 0 for least squares (default: {iterations})")
    parser.add_argument("--min-samples", type=int, default=min_samples,
                        help=f"notes with fewer usable samples are left unsupported (default: {min_samples})")
    add_jobs_argument(parser)


def fitter_from_args(args: argparse.Namespace, plate_size_mm: tuple[float, float] | None = None) -> Any:
    """A :class:`~chladni_models.fitting.fitter.PlateFitter` configured from the parsed options, its parameters checked
    (a bad one is an :class:`InputError` naming its option, before any input is read)."""
    from chladni_models.core.errors import InputError
    from chladni_models.fitting.fitter import InvalidParameterError, PlateFitter

    check_workers("--jobs", args.jobs)
    fitter = PlateFitter(span=args.span, degree=args.degree, grid=args.grid, iterations=args.iterations,
                         min_samples=args.min_samples, plate_size_mm=plate_size_mm, jobs=args.jobs,
                         progress=show_progress(args))
    try:
        return fitter.check_params()
    except InvalidParameterError as exc:
        raise InputError(None, f"--{exc.parameter.replace('_', '-')}: {exc.problem}") from None


def fit_summary_line(out: str, fitter: Any, elapsed_s: float) -> str:
    """One-line result summary of a fit written to ``out``."""
    import numpy as np

    c = fitter.counts_
    model = fitter.model_
    per_note = np.array(c["per_note"])
    unfitted = [model.notes["name"].iloc[k] for k in fitter.unfitted_notes_]
    se = np.hypot(model.fields["se_dx_mm"], model.fields["se_dy_mm"])
    se_med = float(np.nanmedian(se)) if np.isfinite(se).any() else float("nan")
    spans = fitter.spans_[np.isfinite(fitter.spans_)]
    span_text = (f"span {np.median(spans):g}" if spans.size and np.ptp(spans) == 0 else
                 f"span {spans.min():g}-{spans.max():g} (median {np.median(spans):g})" if spans.size else "no span")
    return (f"{out}: {model.n_notes} notes, grid {model.grid_shape[0]}x{model.grid_shape[1]}, "
            f"{c['used']} of {c['rows']} samples used ({c['non_finite']} non-finite, {c['off_plate']} off the "
            f"plate dropped), median {int(np.median(per_note))} per note, {span_text}, "
            f"{len(unfitted)} note(s) unfitted{(' (' + ', '.join(unfitted) + ')') if unfitted else ''}, "
            f"median standard error {se_med:.4f} mm, {elapsed_s:.1f} s")


def add_task_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that name a task on a plate model: ``--model``, ``--start``, ``--target``, ``--tolerance-mm``
    (the tolerance's default from :data:`chladni_models.core.task.TOLERANCE_MM`)."""
    from chladni_models.core.task import TOLERANCE_MM

    parser.add_argument("--model", required=True, metavar="PLATE.parquet", help="plate model to simulate")
    parser.add_argument("--start", type=positions, required=True, metavar="X,Y[;X,Y...]",
                        help="start position of each particle, mm")
    parser.add_argument("--target", type=positions, required=True, metavar="X,Y[;X,Y...]",
                        help="target of each particle, mm")
    parser.add_argument("--tolerance-mm", type=positive_float, default=TOLERANCE_MM,
                        help=f"arrival radius, mm (default: {TOLERANCE_MM:g})")


def check_minimums(*options: tuple[str, int | None, int]) -> None:
    """Each ``(name, value, least)``: a value below its least is a one-line error naming the option (None: not
    given, not checked). The one check of the stages' whole-number options."""
    from chladni_models.core.errors import InputError

    for name, value, least in options:
        if value is not None and value < least:
            raise InputError(None, f"{name} must be at least {least}, got {value}")


def rig_session(given: str | None, name: str) -> Any:
    """The session folder of a command on a rig: ``given`` (``--session``), or ``rig-sessions/NAME-<UTC time>``;
    checked as :func:`chladni_models.rig.check_session_folder` checks it (a one-line error for one that exists)."""
    import datetime

    from chladni_models.rig import check_session_folder

    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S")
    return check_session_folder(given or f"rig-sessions/{name}-{stamp}")


def rig_play_limit(config: Any, option: str, value: int | None) -> int:
    """Plays allowed by ``option`` on the rig of ``config``: ``value``, or the rig's safety limit when None; a
    one-line error for a value above it."""
    from chladni_models.core.errors import InputError

    limit = config.safety.max_plays_per_episode
    if value is not None and value > limit:
        raise InputError(None, f"{option} {value} is above the rig's safety.max_plays_per_episode {limit}")
    return value or limit
