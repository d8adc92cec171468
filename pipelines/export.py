"""Export for other tools: a plate model as the lab's MATLAB maps, or results as CSV.

--format mat writes a plate model (PLATE.parquet) in the layout of the lab's MATLAB maps, the one chladni
import-mat reads: mapGrid(1..n) with gU, gV and STD in plate units (mm over the plate size) on the plate's grid,
and modeInfo (freq in Hz, amp, duration in ms). Importing it again with the same --plate-size-mm gives the
fields back bit for bit for maps that came from MATLAB; the layout has one noise value per node, so per-axis
noise is written as its RMS length, and standard errors, support counts and provenance are not kept.

--format csv writes an evaluation (the JSON of chladni evaluate --out: one row per controller, with the 95 %
Wilson interval of each success rate) or any table of this package (trajectories of chladni simulate --out, a
run's learning_log.parquet, a plate model's long table, ...) as CSV with a header row, NaN as an empty field.

The format is taken from the suffix of --out (.mat, .csv) unless --format says it.
"""

from __future__ import annotations

import argparse
import logging

logger = logging.getLogger(__name__)

#: Output formats by the suffix of --out.
FORMATS = {".mat": "mat", ".csv": "csv"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="FILE",
                        help="plate model (.parquet) for mat; evaluation (.json) or table (.parquet) for csv")
    parser.add_argument("--format", choices=sorted(set(FORMATS.values())),
                        help="mat (the lab's MATLAB maps) or csv (default: from the suffix of --out)")
    parser.add_argument("--out", required=True, metavar="OUT.mat|OUT.csv", help="output file")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_file
    from chladni_models.plates.matlab import write_mat_maps
    from chladni_models.plates.model import PlateModel
    from chladni_models.runs.evaluation import export_csv

    out = check_output_file(args.out)
    implied = FORMATS.get(out.suffix.lower())
    fmt = args.format or implied
    if fmt is None:
        raise InputError(out, "give --format mat or csv, or an output name ending in .mat or .csv")
    if implied is not None and implied != fmt:
        raise InputError(out, f"--format {fmt} does not write a {out.suffix} file; name it .{fmt}")
    if fmt == "csv":
        what, rows = export_csv(args.source, out)
        print(f"{out}: {rows} rows ({what.replace('_', ' ')} from {args.source})")
        return 0
    if Path(args.source).suffix.lower() == ".json":
        raise InputError(args.source, "is JSON (an evaluation?); --format mat exports plate models, "
                                      "--format csv evaluations")
    model = PlateModel.read(args.source)
    write_mat_maps(model, out)
    w, h = model.plate_size_mm
    size = f"{w:g}" if w == h else f"{w:g},{h:g}"
    print(f"{out}: {model.n_notes} maps on a {model.grid_shape[0]}x{model.grid_shape[1]} grid, plate {w:g} x {h:g} "
          f"mm (read back with: chladni import-mat {out} --plate-size-mm {size} --out PLATE.parquet)")
    finite = np.isfinite(model.std_x_mm) & np.isfinite(model.std_y_mm)
    if not np.array_equal(model.std_x_mm[finite], model.std_y_mm[finite]):
        print("  note: the model's noise differs between x and y; the maps hold its RMS length (STD), which "
              "import-mat splits evenly")
    return 0
