"""Fit a plate model from displacement samples: robust 2-D LOESS of dx, dy and the noise fields per note.

Reads one or more samples tables (columns note, frequency_hz, x_mm, y_mm, dx_mm, dy_mm; written by
`chladni samples` or any other tool) and pools them. The plate size comes from the samples' metadata or
--plate-size-mm; the notes from the metadata or the default chromatic scale. Samples with NaN/infinite values
or off the plate are dropped and counted; notes with too little data and grid nodes outside the samples'
support are left unsupported (n_samples 0, NaN), never extrapolated. See docs/fitting.md.
"""

from __future__ import annotations

import argparse
import logging
import time

from ._common import plate_size

COMMAND = "fit"
ORDER = 50
logger = logging.getLogger(__name__)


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


def add_fit_arguments(parser: argparse.ArgumentParser, default_span: float | str = 0.01) -> None:
    """Options shared by `chladni fit` and `chladni fit-video`."""
    parser.add_argument("--span", type=span_value, default=default_span, metavar="auto|FRACTION",
                        help="fraction of a note's samples in each local fit, or 'auto' to choose it per note "
                             f"by generalised cross-validation (default: {default_span})")
    parser.add_argument("--degree", type=int, choices=(1, 2), default=2,
                        help="local polynomial degree (default: 2)")
    parser.add_argument("--grid", type=int, default=21, help="grid nodes per axis (default: 21, as the lab's "
                                                             "MATLAB maps)")
    parser.add_argument("--iterations", type=int, default=2,
                        help="robustness (bisquare) iterations, 0 for least squares (default: 2)")
    parser.add_argument("--min-samples", type=int, default=50,
                        help="notes with fewer usable samples are left unsupported (default: 50)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default: 2)")


def fitter_from_args(args: argparse.Namespace, plate_size_mm: tuple[float, float] | None = None):
    """A :class:`~chladni_models.fitting.PlateFitter` configured from the parsed options."""
    import sys

    from chladni_models.errors import InputError
    from chladni_models.fitting import PlateFitter

    if args.grid < 2:
        raise InputError(None, f"--grid must be at least 2, got {args.grid}")
    if args.jobs < 1:
        raise InputError(None, f"--jobs must be at least 1, got {args.jobs}")
    if not 0 <= args.iterations <= 10:
        raise InputError(None, f"--iterations must be 0-10, got {args.iterations}")
    return PlateFitter(span=args.span, degree=args.degree, grid=args.grid, iterations=args.iterations,
                       min_samples=args.min_samples, plate_size_mm=plate_size_mm, jobs=args.jobs,
                       progress=sys.stderr.isatty())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("samples", nargs="+", metavar="SAMPLES.parquet", help="samples table(s), pooled")
    parser.add_argument("--out", required=True, metavar="PLATE.parquet", help="output plate model")
    parser.add_argument("--plate-size-mm", type=plate_size, default=None, metavar="W[,H]",
                        help="plate width (and height) in mm when the samples carry no plate metadata")
    add_fit_arguments(parser)


def read_samples(paths: list[str]):
    """Read and pool samples tables; returns (frame, metadata of the pool, upstream provenance list)."""
    import pandas as pd

    from chladni_models.errors import InputError
    from chladni_models.fileio import read_parquet_table
    from chladni_models.fitting import SAMPLE_COLUMNS

    frames, upstream = [], []
    plate = notes = None
    plate_from = notes_from = None
    for path in paths:
        frame, meta = read_parquet_table(path, required=list(SAMPLE_COLUMNS), what="samples table")
        frames.append(frame)
        if meta.get("provenance"):
            upstream.append(meta["provenance"])
        if meta.get("plate"):
            if plate is not None and meta["plate"] != plate:
                raise InputError(path, f"plate {meta['plate']} differs from {plate} in {plate_from}")
            plate, plate_from = meta["plate"], path
        if meta.get("notes"):
            if notes is not None and meta["notes"] != notes:
                raise InputError(path, f"note table differs from the one in {notes_from}")
            notes, notes_from = meta["notes"], path
    pooled = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
    meta = {}
    if plate:
        meta["plate"] = plate
    if notes:
        meta["notes"] = notes
    return pooled, meta, upstream


def summary_line(out: str, fitter, elapsed_s: float) -> str:
    """One-line result summary."""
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


def run(args: argparse.Namespace) -> int:
    fitter = fitter_from_args(args, args.plate_size_mm)
    frame, meta, upstream = read_samples(args.samples)
    start = time.perf_counter()
    fitter.fit(frame, meta, source=args.samples[0] if len(args.samples) == 1 else None,
               sources=args.samples, upstream=upstream, producer="chladni fit")
    model = fitter.to_model()
    model.write(args.out)
    print(summary_line(args.out, fitter, time.perf_counter() - start))
    return 0
