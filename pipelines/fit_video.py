"""From a recording folder straight to a plate model: track the particles, extract samples, fit.

The lab's one command: `chladni track` + `chladni samples` + `chladni fit` in one go, with progress bars and
a summary paragraph at the end (samples per note, notes with too little data, median fit error estimate).
--tracks-out and --samples-out keep the intermediate tables when wanted. Fit options as for `chladni fit`.
"""

from __future__ import annotations

import argparse
import logging
import time

from .fit import add_fit_arguments, fitter_from_args, summary_line

COMMAND = "fit-video"
ORDER = 55
logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="RECORDING_DIR", help="recording folder (recording.json, frames, "
                                                                   "plays)")
    parser.add_argument("--out", required=True, metavar="PLATE.parquet", help="output plate model")
    parser.add_argument("--tracks-out", metavar="TRACKS.parquet", help="also write the tracks table")
    parser.add_argument("--samples-out", metavar="SAMPLES.parquet", help="also write the samples table")
    add_fit_arguments(parser)


def summary_paragraph(fitter, samples_counts: dict, elapsed_s: float) -> str:
    """The end-of-run paragraph: samples per note, notes short of data, median fit error estimate."""
    import numpy as np

    model = fitter.model_
    per_note = np.array(fitter.counts_["per_note"])
    few = [f"{model.notes['name'].iloc[k]} ({per_note[k]})" for k in range(model.n_notes)
           if per_note[k] < max(fitter.min_samples, 200)]
    se = np.hypot(model.fields["se_dx_mm"], model.fields["se_dy_mm"])
    mag = np.hypot(model.dx_mm, model.dy_mm)
    rel = []
    for k in range(model.n_notes):
        ok = np.isfinite(se[k]) & np.isfinite(mag[k])
        if ok.any() and np.sqrt(np.mean(mag[k][ok] ** 2)) > 0:
            rel.append(np.sqrt(np.mean(se[k][ok] ** 2)) / np.sqrt(np.mean(mag[k][ok] ** 2)))
    rel_text = f"{np.median(rel):.3f}" if rel else "n/a"
    se_text = f"{np.nanmedian(se):.4f} mm" if np.isfinite(se).any() else "n/a"
    return (f"Fitted {model.n_notes} notes from {fitter.counts_['used']} samples "
            f"({int(per_note.min())}-{int(per_note.max())} per note, median {int(np.median(per_note))}); "
            f"sample extraction counts: {samples_counts}. "
            f"Notes with little data (< {max(fitter.min_samples, 200)} samples): "
            f"{', '.join(few) if few else 'none'}; unfitted: "
            f"{', '.join(model.notes['name'].iloc[k] for k in fitter.unfitted_notes_) or 'none'}. "
            f"Median fit error estimate (standard error of the mean field): {se_text}, "
            f"median over notes of RMS error / RMS displacement {rel_text}. Total {elapsed_s:.1f} s.")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from chladni_models.fileio import provenance, write_parquet_table
    from chladni_models.samples import extract_samples
    from chladni_models.tracking import track_recording

    start = time.perf_counter()
    fitter = fitter_from_args(args)
    progress = sys.stderr.isatty()
    recording = Path(args.recording)
    tracks, tracks_meta = track_recording(recording, jobs=args.jobs, progress=progress)
    if args.tracks_out:
        write_parquet_table(tracks, args.tracks_out, tracks_meta)
    samples, samples_meta = extract_samples(tracks, recording)
    samples_meta = dict(samples_meta)
    samples_meta.setdefault("provenance", provenance("chladni fit-video (samples)", {},
                                                     upstream=[tracks_meta.get("provenance", {})]))
    if args.samples_out:
        write_parquet_table(samples, args.samples_out, samples_meta)
    fitter.fit(samples, samples_meta, source=str(recording), upstream=[samples_meta["provenance"]],
               producer="chladni fit-video")
    fitter.model_.provenance["parameters"]["recording"] = str(recording)
    model = fitter.to_model()
    model.write(args.out)
    elapsed = time.perf_counter() - start
    print(summary_line(args.out, fitter, elapsed))
    print(summary_paragraph(fitter, samples_meta.get("counts", {}), elapsed))
    return 0
