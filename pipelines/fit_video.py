"""From a recording folder straight to a plate model: track the particles, extract samples, fit.

The lab's one command: `chladni track` + `chladni samples` + `chladni fit` in one go, with progress bars and
a summary paragraph at the end (samples per note, notes with too little data, median fit error estimate).
--tracks-out and --samples-out keep the intermediate tables when wanted; the outputs are written all or none
(after the fit; a failure leaves every pre-existing one as it was). Fit options as for `chladni fit`, except
that --span defaults to auto: a recording's data budget varies, and balls gather on the nodal lines.
"""

from __future__ import annotations

import argparse
import logging
import time

from ._common import add_fit_arguments, fit_summary_line, fitter_from_args

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="RECORDING_DIR", help="recording folder (recording.json, frames, "
                                                                   "plays)")
    parser.add_argument("--out", required=True, metavar="PLATE.parquet", help="output plate model")
    parser.add_argument("--tracks-out", metavar="TRACKS.parquet", help="also write the tracks table")
    parser.add_argument("--samples-out", metavar="SAMPLES.parquet", help="also write the samples table")
    add_fit_arguments(parser, default_span="auto")


def summary_paragraph(fitter, samples_counts: dict, elapsed_s: float) -> str:
    """The end-of-run paragraph: samples per note, notes with little data, median fit error estimate."""
    import numpy as np

    model = fitter.model_
    names = model.notes["name"]
    per_note = np.array(fitter.counts_["per_note"])
    fitted = [k for k in range(model.n_notes) if k not in set(fitter.unfitted_notes_)]
    unplayed = int(np.sum(per_note == 0))
    little = max(fitter.min_samples, 200)
    few = [f"{names.iloc[k]} ({per_note[k]})" for k in range(model.n_notes) if 0 < per_note[k] < little]
    unfitted_played = [names.iloc[k] for k in fitter.unfitted_notes_ if per_note[k] > 0]
    se = np.hypot(model.fields["se_dx_mm"], model.fields["se_dy_mm"])
    mag = np.hypot(model.dx_mm, model.dy_mm)
    rel = []
    for k in fitted:
        ok = np.isfinite(se[k]) & np.isfinite(mag[k])
        if ok.any() and np.sqrt(np.mean(mag[k][ok] ** 2)) > 0:
            rel.append(np.sqrt(np.mean(se[k][ok] ** 2)) / np.sqrt(np.mean(mag[k][ok] ** 2)))
    played = per_note[per_note > 0]
    spans = fitter.spans_[np.isfinite(fitter.spans_)]
    return (f"Fitted {len(fitted)} of {model.n_notes} notes from {fitter.counts_['used']} samples "
            f"({int(played.min()) if played.size else 0}-{int(played.max()) if played.size else 0} per played "
            f"note, median {int(np.median(played)) if played.size else 0}; {unplayed} note(s) not played); "
            f"sample extraction: {samples_counts}. "
            f"Notes with little data (< {little} samples): {', '.join(few) if few else 'none'}; "
            f"played but unfitted: {', '.join(unfitted_played) if unfitted_played else 'none'}. "
            f"Span per note {spans.min():g}-{spans.max():g}. " if spans.size else "No note fitted. "
            ) + (f"Median fit error estimate (standard error of the mean field): "
                 f"{np.nanmedian(se):.4f} mm, i.e. {np.median(rel):.3f} of the RMS displacement (median over "
                 f"fitted notes). Total {elapsed_s:.1f} s." if rel else f"Total {elapsed_s:.1f} s.")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from tqdm import tqdm

    from chladni_models.fileio import atomic_paths, check_output_files, provenance, write_parquet_table
    from chladni_models.samples import extract_samples
    from chladni_models.tracking import track_recording

    start = time.perf_counter()
    fitter = fitter_from_args(args)
    outputs = [args.out, args.tracks_out, args.samples_out]
    check_output_files(outputs)
    progress = sys.stderr.isatty()
    recording = Path(args.recording)
    # One line for the stages: sample extraction has no bar of its own and takes seconds on a full recording.
    with tqdm(total=3, desc="fit-video", disable=None, leave=False,
              bar_format="{desc}: {n_fmt}/{total_fmt} stages [{elapsed}{postfix}]") as stages:
        stages.set_postfix_str("tracking")
        tracks, tracks_meta = track_recording(recording, jobs=args.jobs, progress=progress)
        stages.update()
        stages.set_postfix_str(f"samples from {len(tracks)} track rows")
        samples, samples_meta = extract_samples(tracks, recording)
        if not args.tracks_out:
            del tracks  # not kept: hundreds of MB on a full recording, not needed by the fit
        stages.update()
        samples_meta = dict(samples_meta)
        samples_meta.setdefault("provenance", provenance("chladni fit-video (samples)", {},
                                                         upstream=[tracks_meta.get("provenance", {})]))
        stages.set_postfix_str(f"fitting {len(samples)} samples")
        fitter.fit(samples, samples_meta, source=str(recording), upstream=[samples_meta["provenance"]],
                   producer="chladni fit-video")
        fitter.model_.provenance["parameters"]["recording"] = str(recording)
        model = fitter.to_model()
        stages.update()
    # All or nothing: the three outputs are written at the end and renamed into place together, so a failure
    # (a full disk, an interrupt) leaves each pre-existing one as it was and none of the new ones.
    with atomic_paths(outputs) as (out_tmp, tracks_tmp, samples_tmp):
        if tracks_tmp is not None:
            write_parquet_table(tracks, tracks_tmp, tracks_meta)
        if samples_tmp is not None:
            write_parquet_table(samples, samples_tmp, samples_meta)
        model.write(out_tmp)
    elapsed = time.perf_counter() - start
    print(fit_summary_line(args.out, fitter, elapsed))
    print(summary_paragraph(fitter, samples_meta.get("counts", {}), elapsed))
    return 0
