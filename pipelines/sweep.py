"""Run a sweep: every combination of the plates, tasks, algorithms, settings, episode budgets and seeds of a
sweep file, each trained and evaluated as `chladni train` + `chladni evaluate` would, on Dask.

Without --scheduler a local cluster of --workers processes (default: the machine's cores) runs the cells; with
it the cells go to that Dask scheduler (`dask scheduler`, `dask worker`), whose workers must see DIR at the same
path. DIR receives one folder per cell (cells/CELL: the run folder, evaluation.json, cell.json), results.parquet
(a row per cell, rewritten as cells finish) and index.html (the cells compared). Running the same command again
skips finished cells and continues interrupted ones from their checkpoints; a failed cell is recorded with its
error and the others go on (exit code 1 when any failed). See docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import logging

from ._common import MAX_JOBS, check_workers, show_progress

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file (see docs/sweeps.md)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder: new, or that of an earlier run of the sweep (finished cells are kept)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="address of a Dask scheduler, e.g. tcp://10.0.0.5:8786 (default: a local cluster)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help=f"worker processes of the local cluster, 1-{MAX_JOBS} (default: the cores of this "
                             f"machine)")


def run(args: argparse.Namespace) -> int:
    import os
    import sys

    from chladni_models.core.errors import InputError
    from chladni_models.sweep import read_sweep, run_sweep

    if args.workers is not None and args.scheduler is not None:
        raise InputError(None, "--workers sizes the local cluster: the workers of --scheduler are started with "
                               "dask worker")
    check_workers("--workers", args.workers)
    if not args.out:
        raise InputError(None, "an output folder name is empty")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise InputError(args.out, "is a file; give a folder for the sweep's output")
    sweep = read_sweep(args.sweep)

    def on_row(row: dict) -> None:
        if row.get("status") != "ok":
            print(f"{row['cell']}: failed: {row.get('error')}", file=sys.stderr)

    outcome = run_sweep(sweep, args.out, scheduler=args.scheduler, workers=args.workers, progress=show_progress(args),
                        on_row=on_row)
    where = f"on {outcome.workers} worker(s) in {outcome.wall_s:.1f} s" if outcome.ran else "nothing to run"
    print(f"{outcome.out}: {outcome.cells} cells ({outcome.skipped} finished before, {outcome.ran} run now, "
          f"{where}; {outcome.failed} failed); table {outcome.table}, page {outcome.page}")
    return 1 if outcome.failed else 0
