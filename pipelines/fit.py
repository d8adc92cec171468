"""Fit a plate model from displacement samples: robust 2-D LOESS of dx, dy and the noise fields per note.

Reads one or more samples tables (columns note, frequency_hz, x_mm, y_mm, dx_mm, dy_mm; written by
`chladni samples` or any other tool) and pools them; a table of another kind (a plate model, tracks) is
refused. The plate size comes from the samples' metadata or --plate-size-mm; the notes from the metadata or
the default chromatic scale. Samples with NaN/infinite values or off the plate are dropped and counted; notes
with too little data and grid nodes outside the samples' support are left unsupported (n_samples 0, NaN),
never extrapolated. See docs/fitting.md.
"""

from __future__ import annotations

import argparse
import logging
import time

from ._common import add_fit_arguments, fit_summary_line, fitter_from_args, plate_size

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("samples", nargs="+", metavar="SAMPLES.parquet", help="samples table(s), pooled")
    parser.add_argument("--out", required=True, metavar="PLATE.parquet", help="output plate model")
    parser.add_argument("--plate-size-mm", type=plate_size, default=None, metavar="W[,H]",
                        help="plate width (and height) in mm when the samples carry no plate metadata")
    add_fit_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from chladni_models.core.fileio import check_output_file
    from chladni_models.fitting.samples import pool_samples

    fitter = fitter_from_args(args, args.plate_size_mm)
    check_output_file(args.out)
    frame, meta, upstream = pool_samples(args.samples)
    start = time.perf_counter()
    fitter.fit(frame, meta, source=args.samples[0] if len(args.samples) == 1 else None,
               sources=args.samples, upstream=upstream, producer="chladni fit")
    model = fitter.to_model()
    model.write(args.out)
    print(fit_summary_line(args.out, fitter, time.perf_counter() - start))
    return 0
