"""Running a sweep on Dask: the local cluster or a scheduler's workers, the results table as cells finish.

:func:`run_sweep` prepares the output folder (``OUT/sweep.json``, the plates, one folder per cell), submits
every unfinished cell to a ``dask.distributed`` cluster (:func:`~chladni_models.sweep.cell.run_cell` on a
worker) and rewrites ``OUT/results.parquet`` (atomically) each time a cell finishes, then writes the page
``OUT/index.html``. Without a scheduler address it starts a local cluster of worker processes sized to the
machine (one cell at a time per worker); with one, it submits to that scheduler, whose workers must see OUT at
the same path (a shared file system). Each worker runs BLAS and torch on one thread: set once where the workers
start (the environment of the local cluster's workers, and a worker plugin for any worker, started here or by
``dask worker``). A worker lost midway has its cells run again elsewhere (Dask reschedules them), continuing
from their last checkpoint; a cell's row is written by the cell when it finishes (the driver adds when it arrived), and
a cell found finished is not run again, so no cell is counted twice.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from chladni_models.core.cluster import dask_client
from chladni_models.core.errors import InputError
from chladni_models.core.fileio import atomic_path, check_output_folder, provenance, sha256_file, write_parquet_table
from chladni_models.sweep.cell import CELL_FILE, read_cell_record, run_cell, write_cell_record
from chladni_models.sweep.spec import Sweep

__all__ = ["RESULTS_COLUMNS", "RESULTS_FILE", "SweepOutcome", "results_frame", "run_sweep"]

logger = logging.getLogger(__name__)

#: The results table inside the output folder.
RESULTS_FILE = "results.parquet"
#: The page comparing the cells inside the output folder.
PAGE_FILE = "index.html"
#: The marker of a sweep's output folder.
MARKER_FILE = "sweep.json"
_MARKER_FORMAT = "chladni-sweep"
#: Columns of the results table, in this order (see docs/sweeps.md).
RESULTS_COLUMNS = (
    "cell", "status", "error", "plate", "task", "n_particles", "start_json", "target_json", "tolerance_mm", "algo",
    "setting", "settings_json", "episodes", "seed",
    "success_rate", "success_low", "success_high", "successes", "rollouts", "median_plays", "plays_q25",
    "plays_q75", "return_60", "lost_rate", "median_plays_over_dp", "random_success_rate", "random_median_plays",
    "greedy_success_rate", "greedy_median_plays", "dp_success_rate", "dp_median_plays", "transitions",
    "curve_episodes", "curve_success",
    "train_s", "evaluate_s", "cell_s", "cpu_s", "queued_s", "started_unix", "finished_unix", "received_unix", "worker",
    "attempts",
    "model_sha256", "policy_sha256", "evaluation_sha256", "fingerprint")
#: Whole-number columns of the results table (nullable: a failed cell has no metrics); text columns.
_INT_COLUMNS = ("n_particles", "episodes", "seed", "successes", "rollouts", "transitions", "attempts")
_TEXT_COLUMNS = ("cell", "status", "error", "plate", "task", "start_json", "target_json", "algo", "setting",
                 "settings_json", "worker", "model_sha256", "policy_sha256", "evaluation_sha256", "fingerprint")


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    out : Path
        The output folder; ``table`` and ``page`` the results table and page in it.
    cells : int
        Cells of the sweep; ``skipped`` those finished before (not run again), ``ran`` those run now, ``failed``
        those whose row says failed.
    wall_s : float
        Seconds from the first submission to the last result (0 when nothing ran).
    workers : int
        Workers of the cluster when the cells were submitted.
    """

    out: Path
    table: Path
    page: Path
    cells: int
    skipped: int
    ran: int
    failed: int
    wall_s: float
    workers: int


def _prepare_out(out: Path, sweep: Sweep) -> None:
    """A new output folder, or one of an earlier run of a sweep (its marker); anything else is refused."""
    marker = out / MARKER_FILE
    if out.exists() and not out.is_dir():
        raise InputError(out, "is a file; give a folder for the sweep's output")
    check_output_folder(out, force=True)  # its parent: a writable folder (an existing sweep's folder is resumed)
    if out.is_dir() and any(out.iterdir()) and not marker.is_file():
        raise InputError(out, f"exists and is not the output of chladni sweep (no {MARKER_FILE}): give another --out")
    if marker.is_file():
        try:
            doc = json.loads(marker.read_text())
        except (OSError, ValueError):
            doc = None
        if not isinstance(doc, dict) or doc.get("format") != _MARKER_FORMAT:
            raise InputError(marker, "is not the marker of a chladni sweep output folder")


def _write_marker(out: Path, sweep: Sweep) -> None:
    try:
        (out / "cells").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, f"cannot write ({exc.strerror or exc})") from None
    with atomic_path(out / MARKER_FILE) as tmp:
        tmp.write_text(json.dumps({"format": _MARKER_FORMAT, "version": 1, "name": sweep.name,
                                   "sweep_file": str(sweep.path), "sweep_sha256": sweep.sha256}, indent=1) + "\n")


def _plate_files(sweep: Sweep, out: Path) -> dict[str, Path]:
    """Each plate as a plate-model file: given ones as they are, reference plates and MATLAB maps written once
    into ``OUT/plates`` (kept: a plate file rewritten would have another sha256, and its cells would run again)."""
    from chladni_models.plates.model import PlateModel

    paths = {}
    for name, entry in sweep.plates.items():
        if "model" in entry:
            paths[name] = Path(entry["model"])
            continue
        path = out / "plates" / f"{name}.parquet"
        if not path.is_file():
            if "reference" in entry:
                from chladni_models.plates.reference import reference_plate

                options = {k: entry[k] for k in ("grid", "n_notes", "plate_size_mm") if k in entry}
                model = reference_plate(entry["reference"], **options)
            else:
                from chladni_models.plates.matlab import read_mat_maps

                model = read_mat_maps(entry["mat"], plate_size_mm=entry.get("plate_size_mm", 50.0),
                                      mode_info=entry.get("mode_info"))
            with atomic_path(path) as tmp:
                model.write(tmp)
        paths[name] = path
    for path in paths.values():
        PlateModel.read(path)  # a bad model file fails now, naming it, not in every cell
    return paths


def _check_tasks(sweep: Sweep, plates: dict[str, Path]) -> None:
    from chladni_models.plates.model import PlateModel
    from chladni_models.runs.training import check_positions

    checked = set()
    for cell in sweep.cells:
        if (cell.plate, cell.task) in checked:
            continue
        checked.add((cell.plate, cell.task))
        try:
            check_positions(cell.start, cell.target, PlateModel.read(plates[cell.plate]),
                            names=(f"tasks.{cell.task}.start", f"tasks.{cell.task}.target"))
        except InputError as exc:
            raise InputError(sweep.path, f"{exc.problem} of plates.{cell.plate}") from None


def results_frame(rows: list[dict[str, Any]]) -> Any:
    """The results table of ``rows`` (one per cell): the columns of :data:`RESULTS_COLUMNS`, in that order."""
    import pandas as pd

    frame = pd.DataFrame([{k: row.get(k) for k in RESULTS_COLUMNS} for row in rows], columns=list(RESULTS_COLUMNS))
    # The same types whether a row came from its worker or back from cell.json (where NaN is null).
    for col in RESULTS_COLUMNS:
        if col in ("curve_episodes", "curve_success"):
            frame[col] = [list(v) if isinstance(v, list | tuple) else [] for v in frame[col]]
        elif col in _INT_COLUMNS:
            frame[col] = pd.array(pd.to_numeric(frame[col], errors="coerce"), dtype="Int64")
        elif col in _TEXT_COLUMNS:
            frame[col] = frame[col].map(lambda v: "" if v is None else str(v)).astype(object)
        else:
            frame[col] = pd.to_numeric(frame[col], errors="coerce").astype(float)
    return frame


def _write_table(path: Path, rows: list[dict[str, Any]], prov: dict[str, Any], sweep: Sweep) -> None:
    write_parquet_table(results_frame(rows), path, {"table": "sweep_results", "columns": list(RESULTS_COLUMNS),
                                                    "sweep": sweep.name, "provenance": prov})


def run_sweep(sweep: Sweep, out: str | os.PathLike[str], *, scheduler: str | None = None,
              workers: int | None = None, progress: bool = False, connect_timeout_s: float = 20.0,
              on_row: Callable[[dict[str, Any]], None] | None = None) -> SweepOutcome:
    """Run every unfinished cell of ``sweep`` into ``out`` and write its results table and page.

    Parameters
    ----------
    sweep : Sweep
        From :func:`~chladni_models.sweep.read_sweep`.
    out : path-like
        The output folder: new, or the folder of an earlier run of this (or a grown) sweep, whose finished
        cells are kept and not run again.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``); default: a local cluster.
    workers : int, optional
        Worker processes of the local cluster (default: the machine's cores).
    progress : bool
        A tqdm bar of the cells on stderr.
    connect_timeout_s : float
        How long to wait for the scheduler.
    on_row : callable, optional
        Called with each cell's row as it arrives (the command line prints failures).

    Raises
    ------
    InputError
        An output folder that is not a sweep's, a plate that does not read, a task off a plate, a cell folder
        of other parameters, a scheduler that cannot be reached.
    """

    out = Path(out)
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    created = not out.exists()
    _prepare_out(out, sweep)
    if created:  # made now, to be locked before anything is run (a failed run takes it away again)
        try:
            out.mkdir(parents=True)
        except OSError as exc:
            raise InputError(out, f"cannot create ({exc.strerror or exc})") from None
    lock = _lock_folder(out)
    try:
        return _run_sweep(sweep, out, scheduler, workers, progress, connect_timeout_s, on_row)
    except Exception:
        if created and not any((out / "cells").glob(f"*/{CELL_FILE}")):
            # A fault before any cell finished (a full disk, a plate that does not read): nothing to resume, so
            # the folder this run made goes (a re-run starts clean), and no debris is left.
            shutil.rmtree(out, ignore_errors=True)
        raise
    finally:
        if lock is not None:
            os.close(lock)  # the lock goes with the descriptor (and with the process, however it ends)


def _lock_folder(out: Path) -> int | None:
    """Hold an exclusive lock on the folder ``out`` for this sweep (``flock`` on the folder itself: no file in it);
    the descriptor, or None where there are no such locks.

    Raises
    ------
    InputError
        Another sweep holds the folder.
    """
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks on folders
        return None
    fd = os.open(out, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise InputError(out, "is in use by another sweep running on it: wait for that one to end, or give "
                              "another --out") from None
    return fd


def _run_sweep(sweep: Sweep, out: Path, scheduler: str | None, workers: int | None, progress: bool,
               connect_timeout_s: float, on_row: Callable[[dict[str, Any]], None] | None) -> SweepOutcome:
    from chladni_models.core.progress import progress_bar

    plates = _plate_files(sweep, out)
    _check_tasks(sweep, plates)
    digests = {name: sha256_file(path) for name, path in plates.items()}
    prov = provenance("chladni sweep", {"sweep": sweep.name, "sweep_file": str(sweep.path),
                                        "sweep_sha256": sweep.sha256, "scheduler": scheduler, "workers": workers,
                                        "cells": len(sweep.cells)},
                      sources=[sweep.path, *dict.fromkeys(plates.values())])
    rows: dict[str, dict[str, Any]] = {}
    specs = []
    fresh = []
    for cell in sweep.cells:  # every cell checked before anything is written
        folder = out / "cells" / cell.id
        fingerprint = cell.fingerprint(digests[cell.plate])
        parameters = folder / "parameters.json"
        if parameters.is_file():
            try:
                known = json.loads(parameters.read_text()).get("fingerprint")
            except (OSError, ValueError, AttributeError):
                known = None
            if known != fingerprint:
                raise InputError(parameters, f"cell {cell.id} was run with other parameters or another plate model; "
                                             f"give another --out (or delete {folder})")
        else:
            fresh.append((cell, parameters, fingerprint))
        record = read_cell_record(folder)
        if record is not None and record.get("status") == "ok" and record.get("fingerprint") == fingerprint:
            rows[cell.id] = record
            continue
        specs.append({**cell.parameters(), "cell": cell.id, "folder": str(folder.resolve()),
                      "model_path": str(plates[cell.plate].resolve()), "model_sha256": digests[cell.plate],
                      "fingerprint": fingerprint})
    _write_marker(out, sweep)
    for cell, parameters, fingerprint in fresh:
        with atomic_path(parameters) as tmp:
            tmp.write_text(json.dumps({**cell.parameters(), "model_sha256": digests[cell.plate],
                                       "fingerprint": fingerprint}, indent=1) + "\n")
    order = [c.id for c in sweep.cells]
    table = out / RESULTS_FILE

    def write() -> None:
        _write_table(table, [rows[c] for c in order if c in rows], prov, sweep)

    write()
    skipped = len(rows)
    wall = 0.0
    n_workers = 0
    if specs:
        with dask_client(scheduler, workers, connect_timeout_s) as client:
            from distributed import as_completed

            n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
            token = secrets.token_hex(4)
            t0 = time.perf_counter()
            futures = {}
            for spec in specs:
                spec["submitted_unix"] = time.time()
                future = client.submit(run_cell, spec, key=f"chladni-cell-{spec['cell']}-{token}", pure=False)
                futures[future] = spec
            with progress_bar(total=len(specs), desc="sweep", unit="cell", disable=None if progress else True) as bar:
                for future in as_completed(futures, loop=client.loop):
                    spec = futures[future]
                    try:
                        row = future.result()
                    except Exception as exc:  # the engine lost the cell (e.g. KilledWorker): recorded, the others go on
                        row = read_cell_record(spec["folder"]) or {}
                        if row.get("fingerprint") != spec["fingerprint"] or row.get("status") != "ok":
                            row = {**{k: spec[k] for k in ("cell", "plate", "task", "algo", "setting", "episodes",
                                                          "seed", "tolerance_mm", "fingerprint", "model_sha256")},
                                   "status": "failed", "error": f"{type(exc).__name__}: {' '.join(str(exc).split())}"}
                    row["received_unix"] = time.time()  # kept with the row: a re-run shows the same table
                    write_cell_record(spec["folder"], row)
                    rows[spec["cell"]] = row
                    write()
                    bar.update()
                    if on_row is not None:
                        on_row(row)
            wall = time.perf_counter() - t0
    page = out / PAGE_FILE
    from chladni_models.sweep.page import write_page

    write_page(page, sweep, [rows[c] for c in order if c in rows])
    failed = sum(1 for r in rows.values() if r.get("status") != "ok")
    return SweepOutcome(out, table, page, len(sweep.cells), skipped, len(specs), failed, wall, n_workers)
