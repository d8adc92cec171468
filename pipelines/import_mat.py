"""Import the lab's MATLAB plate maps (mapGrid with gU, gV, STD) into a Parquet plate model.

The maps are on a grid over normalised plate coordinates (x right, y down, arrays [row=y, col=x]); they are
scaled to mm by the plate size. modeInfo (freq, amp, duration) is read from MAPS.mat or --mode-info; without
it the chromatic scale from C6 played for 500 ms is assumed.
"""

from __future__ import annotations

import argparse
import logging

from ._common import default_of, plate_size

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.plates.matlab import read_mat_maps

    size = default_of(read_mat_maps, "plate_size_mm")
    parser.add_argument("maps", metavar="MAPS.mat", help="MATLAB file with mapGrid(1..n)")
    parser.add_argument("--mode-info", metavar="MODEINFO.mat", help="MATLAB file with modeInfo (freq, amp, "
                                                                    "duration) if not inside MAPS.mat")
    parser.add_argument("--plate-size-mm", type=plate_size, default=size, metavar="W[,H]",
                        help=f"plate width (and height) in mm (default: {size:g})")
    parser.add_argument("--out", required=True, metavar="PLATE.parquet", help="output plate model")


def run(args: argparse.Namespace) -> int:
    from chladni_models.core.fileio import check_output_file
    from chladni_models.plates.matlab import read_mat_maps

    check_output_file(args.out)
    model = read_mat_maps(args.maps, plate_size_mm=args.plate_size_mm, mode_info=args.mode_info)
    model.write(args.out)
    s = model.summary()
    print(f"{args.out}: {model.n_notes} notes, grid {model.grid_shape[0]}x{model.grid_shape[1]}, plate "
          f"{model.plate_size_mm[0]:g}x{model.plate_size_mm[1]:g} mm, median |d| "
          f"{s['median_displacement_mm']:.3f} mm, max {s['max_displacement_mm']:.2f} mm")
    return 0
