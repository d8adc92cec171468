"""Compare a plate model with a reference: per-note and overall field errors.

Per note: RMSE of the mean field (mm, RMS length of the vector error), relative RMSE (RMSE / RMS of the
reference field), magnitude-weighted median angle error, and noise std ratio. The model is resampled onto the
reference's grid when the grids differ. A model compared with itself gives exactly 0. --out also writes the
comparison, as --json prints it, to a file.
"""

from __future__ import annotations

import argparse

from ._common import print_json, write_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="MODEL.parquet", help="plate model to judge")
    parser.add_argument("reference", metavar="REFERENCE.parquet", help="reference (truth) plate model")
    parser.add_argument("--inner-fraction", type=float, default=1.0,
                        help="compare only the central fraction of the plate (default: 1, all; 0.8: inner 80%%)")
    parser.add_argument("--json", action="store_true", help="print the comparison as JSON")
    parser.add_argument("--out", metavar="COMPARISON.json", help="also write the comparison as JSON to this file")


def run(args: argparse.Namespace) -> int:
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_file
    from chladni_models.plates.compare import compare_models
    from chladni_models.plates.model import PlateModel

    if not 0 < args.inner_fraction <= 1:
        raise InputError(None, f"--inner-fraction must be in (0, 1], got {args.inner_fraction}")
    if args.out:
        check_output_file(args.out)
    model = PlateModel.read(args.model)
    reference = PlateModel.read(args.reference)
    if model.n_notes != reference.n_notes:
        raise InputError(args.model, f"has {model.n_notes} notes but {args.reference} has {reference.n_notes}")
    result = compare_models(model, reference, inner_fraction=args.inner_fraction)
    if args.out:
        write_json(args.out, result)
    if args.json:
        print_json(result)
        return 0

    def f(v: float | None, spec: str = ".3f") -> str:
        return "nan" if v is None else format(v, spec)

    print(f"{args.model} against {args.reference} ({'resampled' if result['resampled'] else 'same grid'}, "
          f"inner fraction {args.inner_fraction:g})")
    print(f"  median relative RMSE {f(result['median_relative_rmse'])} (90th pct "
          f"{f(result['p90_relative_rmse'])}), median RMSE {f(result['median_rmse_mm'], '.4f')} mm, median angle "
          f"error {f(result['median_angle_error_deg'], '.1f')} deg, median noise std ratio "
          f"{f(result['median_noise_std_ratio'])}")
    print(f"  {'note':>4} {'name':>5} {'rmse_mm':>8} {'rel_rmse':>8} {'angle_deg':>9} {'noise_ratio':>11}")
    for p in result["per_note"]:
        print(f"  {p['note']:>4} {p['name']:>5} {f(p['rmse_mm'], '.4f'):>8} {f(p['relative_rmse']):>8} "
              f"{f(p['median_angle_error_deg'], '.1f'):>9} {f(p['noise_std_ratio']):>11}")
    return 0
