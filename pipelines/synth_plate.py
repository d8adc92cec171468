"""Write a physical reference plate (ground truth) as a Parquet plate model.

The forced response of a centrally driven square plate by modal superposition (Tuan et al., JASA 2015),
with particles drifting towards the nodal lines and noise growing with vibration. Each seed is a different
plate (drive offset, anisotropy, detuning, damping, per-note gain); the same seed gives the same plate.
"""

from __future__ import annotations

import argparse

from ._common import default_of, positive_float, random_seed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.plates.model import MAX_GRID
    from chladni_models.plates.reference import reference_plate

    def default(name: str):
        return default_of(reference_plate, name)

    parser.add_argument("--seed", type=random_seed, default=default("seed"),
                        help=f"plate seed (default: {default('seed')})")
    parser.add_argument("--grid", type=int, default=default("grid"),
                        help=f"nodes per axis, 2-{MAX_GRID} (default: {default('grid')}, 1 mm spacing)")
    parser.add_argument("--plate-size-mm", type=positive_float, default=default("plate_size_mm"),
                        help=f"plate side (default: {default('plate_size_mm'):g})")
    parser.add_argument("--notes", type=int, default=default("n_notes"),
                        help=f"number of chromatic notes from C6 (default: {default('n_notes')})")
    parser.add_argument("--duration-ms", type=positive_float, default=default("duration_ms"),
                        help=f"play duration in ms (default: {default('duration_ms'):g})")
    parser.add_argument("--out", required=True, metavar="REFERENCE.parquet", help="output plate model")


def run(args: argparse.Namespace) -> int:
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_file
    from chladni_models.plates.model import MAX_GRID
    from chladni_models.plates.realism import REAL_PLATE_RANGES, plate_statistics
    from chladni_models.plates.reference import reference_plate

    if not 2 <= args.grid <= MAX_GRID:
        raise InputError(None, f"--grid must be 2-{MAX_GRID}, got {args.grid} (a plate of {MAX_GRID}x{MAX_GRID} "
                               f"nodes takes about 2 GB to build)")
    if not 1 <= args.notes <= 128:
        raise InputError(None, f"--notes must be 1-128, got {args.notes}")
    check_output_file(args.out)
    model = reference_plate(args.seed, grid=args.grid, plate_size_mm=args.plate_size_mm, n_notes=args.notes,
                            duration_ms=args.duration_ms)
    model.write(args.out)
    stats = plate_statistics(model)
    parts = []
    for key, value in stats.items():
        lo, hi = REAL_PLATE_RANGES[key]
        flag = "" if lo <= value <= hi else " (outside the real-plate range)"
        parts.append(f"{key} {value:.3f}{flag}")
    print(f"{args.out}: reference plate seed {args.seed}, {model.n_notes} notes, grid {args.grid}x{args.grid}; "
          + ", ".join(parts))
    return 0
