"""From a recording folder straight to a plate model: track the particles, extract samples, fit.

The lab's one command: `chladni track` + `chladni samples` + `chladni fit` in one go, with progress bars and
a summary paragraph at the end (samples per note, notes with too little data, median fit error estimate).
--tracks-out and --samples-out keep the intermediate tables when wanted; the outputs are written all or none
(after the fit; a failure leaves every pre-existing one as it was). Fit options as for `chladni fit`, except
that --span defaults to auto: a recording's data budget varies, and balls gather on the nodal lines.

Several recordings of one plate (or a folder of them) are tracked and sampled on Dask, one task per recording (a
local cluster of --jobs workers, or the workers of --scheduler), and their samples pooled into one plate model
with every recording in its provenance; a line per recording then says how far its samples depart from the
pooled model (the RMS of their residuals over the model's noise: about the same for recordings the pool describes
alike, higher for one that departs; and the median systematic offset per note).
"""

from __future__ import annotations

import argparse
import logging
import time

from ._common import add_fit_arguments, fit_summary_line, fitter_from_args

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
    from chladni_models.fileio import check_output_files
    from chladni_models.sweep.batch import expand_recordings

    start = time.perf_counter()
    fitter = fitter_from_args(args)
    outputs = [args.out, args.tracks_out, args.samples_out]
    check_output_files(outputs)
    recordings = expand_recordings(args.recordings)
    if len(recordings) == 1:
        return _one(args, fitter, outputs, recordings[0], start)
    return _several(args, fitter, outputs, recordings, start)


def _write(outputs: list, model, tracks, tracks_meta, samples, samples_meta) -> None:
    """All or nothing: the outputs are written at the end and renamed into place together, so a failure (a full
    disk, an interrupt) leaves each pre-existing one as it was and none of the new ones."""
    from chladni_models.fileio import atomic_paths, write_parquet_table

    with atomic_paths(outputs) as (out_tmp, tracks_tmp, samples_tmp):
        if tracks_tmp is not None:
            write_parquet_table(tracks, tracks_tmp, tracks_meta)
        if samples_tmp is not None:
            write_parquet_table(samples, samples_tmp, samples_meta)
        model.write(out_tmp)


def _one(args: argparse.Namespace, fitter, outputs: list, recording, start: float) -> int:
    import sys

    from tqdm import tqdm

    from chladni_models.fileio import provenance
    from chladni_models.samples import extract_samples
    from chladni_models.tracking import track_recording

    progress = sys.stderr.isatty()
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
            tracks = None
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
    _write(outputs, model, tracks, tracks_meta, samples, samples_meta)
    elapsed = time.perf_counter() - start
    print(fit_summary_line(args.out, fitter, elapsed))
    print(summary_paragraph(fitter, samples_meta.get("counts", {}), elapsed))
    return 0


def _several(args: argparse.Namespace, fitter, outputs: list, recordings: list, start: float) -> int:
    import sys

    import pandas as pd

    from chladni_models.errors import InputError
    from chladni_models.fileio import provenance
    from chladni_models.recording import open_recording
    from chladni_models.sweep.batch import check_same_plate, departures, pool_recordings, samples_batch
    from chladni_models.sweep.cluster import dask_client
    from chladni_models.tables import TRACKS, table_metadata

    # A missing or broken recording, or one of another plate, fails now, not after tracking the others.
    opened = [open_recording(r) for r in recordings]
    names = [r.name for r in opened]
    if len(set(names)) != len(names):
        raise InputError(None, f"recordings must have distinct names, got {names}")
    for path, rec in zip(recordings[1:], opened[1:], strict=True):
        check_same_plate(path, rec.plate_size_mm, rec.notes, recordings[0], opened[0].plate_size_mm, opened[0].notes)
    with dask_client(args.scheduler, min(args.jobs, len(recordings))) as client:
        parts = samples_batch(client, recordings, keep_tracks=bool(args.tracks_out), progress=sys.stderr.isatty())
    upstream = []
    for recording, (_samples, meta, _tracks, tracks_meta) in zip(recordings, parts, strict=True):
        meta.setdefault("provenance", provenance("chladni fit-video (samples)", {"recording": str(recording)},
                                                 upstream=[tracks_meta.get("provenance", {})]))
        upstream.append(meta["provenance"])
    samples, pooled_meta = pool_recordings([(p[0], p[1]) for p in parts], [str(r) for r in recordings])
    counts = [p[1].get("counts", {}) for p in parts]
    totals = {k: sum(c.get(k, 0) for c in counts) for k in counts[0] if isinstance(counts[0][k], int)}
    samples_meta = {**parts[0][1], **pooled_meta, "counts": {"recordings": len(parts), **totals},
                    "counts_per_recording": counts,
                    "provenance": provenance("chladni fit-video (samples)",
                                             {"recordings": [str(r) for r in recordings]}, upstream=upstream)}
    fitter.fit(samples, samples_meta, upstream=upstream, producer="chladni fit-video")
    fitter.model_.provenance["parameters"]["recordings"] = [str(r) for r in recordings]
    model = fitter.to_model()
    away = departures(model, samples, min_samples=max(fitter.min_samples, 20))
    model.provenance["parameters"]["departures"] = away.to_dict(orient="records")
    tracks = tracks_meta = None
    if args.tracks_out:
        tracks = pd.concat([p[2] for p in parts], ignore_index=True)
        metas = [p[3] for p in parts]
        plate = samples_meta["plate"]
        tracks_meta = table_metadata(TRACKS, plate_size_mm=(plate["width_mm"], plate["height_mm"]),
                                     counts=metas[0].get("counts"), provenance=provenance(
                                         "chladni fit-video (tracks)", {"recordings": [str(r) for r in recordings]},
                                         upstream=[m.get("provenance", {}) for m in metas]),
                                     recordings=[{k: m.get(k) for k in ("recording", "counts")} for m in metas])
    _write(outputs, model, tracks, tracks_meta, samples, samples_meta)
    elapsed = time.perf_counter() - start
    print(fit_summary_line(args.out, fitter, elapsed))
    print(summary_paragraph(fitter, samples_meta["counts"], elapsed))
    for row in away.itertuples():
        print(f"  {row.recording}: {row.samples} samples ({row.samples / len(samples):.0%} of the pool); residuals "
              f"{row.residual_ratio:.2f} x the model's noise, median offset {row.bias_mm:.4f} mm per note "
              f"({row.notes} notes)")
    return 0
