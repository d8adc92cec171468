"""Sweeps on Dask: a sweep file's cells (plates x tasks x algorithms x settings x episodes x seeds), each trained
and evaluated as ``chladni train`` + ``chladni evaluate`` would, on a local cluster or a scheduler's workers.

Read in this order: :mod:`.spec` (the sweep file and its cells), :mod:`.cell` (one cell on a worker),
:mod:`.engine` (:func:`run_sweep`: the cluster, resuming, the results table) and :mod:`.page` (the HTML page).
The format and the folder layout are in docs/sweeps.md.
"""

from __future__ import annotations

from chladni_models.core.cluster import dask_client, map_ordered, pin_threads, restore_allocator
from chladni_models.sweep.cell import run_cell
from chladni_models.sweep.engine import RESULTS_COLUMNS, RESULTS_FILE, SweepOutcome, results_frame, run_sweep
from chladni_models.sweep.spec import Cell, Sweep, read_sweep

__all__ = ["RESULTS_COLUMNS", "RESULTS_FILE", "Cell", "Sweep", "SweepOutcome", "dask_client", "map_ordered",
           "pin_threads", "read_sweep", "restore_allocator", "results_frame", "run_cell", "run_sweep"]
