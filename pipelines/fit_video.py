"""From a recording folder straight to a plate model: track the particles, extract samples, fit.

The lab's one command (:func:`chladni_models.fitting.video.fit_video` does the work): `chladni track` + `chladni
samples` + `chladni fit` in one go, with progress bars and a summary paragraph at the end (samples per note, notes
with too little data, median fit error estimate). --tracks-out and --samples-out keep the intermediate tables when
wanted; the outputs are written all or none (after the fit; a failure leaves every pre-existing one as it was). Fit
options as for `chladni fit`, except that --span defaults to auto: a recording's data budget varies, and balls
gather on the nodal lines.

Several recordings of one plate (or a folder of them) are tracked and sampled on Dask, one task per recording (a
local cluster of --jobs workers, or the workers of --scheduler), and their samples pooled into one plate model with
every recording in its provenance; a line per recording then says how far its samples depart from the pooled model
(the RMS of their residuals over the model's noise: about the same for recordings the pool describes alike, higher
for one that departs; and the median systematic offset per note).
"""

from __future__ import annotations

import argparse
import logging
import time

from ._common import add_fit_arguments, fit_summary_line, fitter_from_args, show_progress

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", nargs="+", metavar="RECORDING_DIR",
                        help="recording folder(s) of one plate (recording.json, frames, plays), or folder(s) of them")
    parser.add_argument("--out", required=True, metavar="PLATE.parquet", help="output plate model")
    parser.add_argument("--tracks-out", metavar="TRACKS.parquet", help="also write the tracks table")
    parser.add_argument("--samples-out", metavar="SAMPLES.parquet", help="also write the samples table")
    add_fit_arguments(parser, default_span="auto")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="several recordings: track them on this Dask scheduler's workers (default: a local "
                             "cluster of --jobs workers)")


def run(args: argparse.Namespace) -> int:

    from chladni_models.core.fileio import check_output_files
    from chladni_models.fitting.video import fit_video, summary_paragraph

    start = time.perf_counter()
    fitter = fitter_from_args(args)
    outputs = [args.out, args.tracks_out, args.samples_out]
    check_output_files(outputs)
    fit = fit_video(args.recordings, fitter=fitter, keep_tracks=bool(args.tracks_out), jobs=args.jobs,
                    scheduler=args.scheduler, progress=show_progress(args))
    _write(outputs, fit)
    elapsed = time.perf_counter() - start
    print(fit_summary_line(args.out, fit.fitter, elapsed))
    print(summary_paragraph(fit.fitter, fit.samples_meta.get("counts", {}), elapsed))
    if fit.departures is not None:
        for row in fit.departures.itertuples():
            print(f"  {row.recording}: {row.samples} samples ({row.samples / len(fit.samples):.0%} of the pool); "
                  f"residuals {row.residual_ratio:.2f} x the model's noise, median offset {row.bias_mm:.4f} mm per "
                  f"note ({row.notes} notes)")
    return 0


def _write(outputs: list, fit) -> None:
    """All or nothing: the outputs are written at the end and renamed into place together, so a failure (a full
    disk, an interrupt) leaves each pre-existing one as it was and none of the new ones."""
    from chladni_models.core.fileio import atomic_paths, write_parquet_table

    with atomic_paths(outputs) as (out_tmp, tracks_tmp, samples_tmp):
        if tracks_tmp is not None:
            write_parquet_table(fit.tracks, tracks_tmp, fit.tracks_meta)
        if samples_tmp is not None:
            write_parquet_table(fit.samples, samples_tmp, fit.samples_meta)
        fit.model.write(out_tmp)
