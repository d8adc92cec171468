"""The lab's one command as a library call: recordings of one plate straight to a plate model.

:func:`fit_video` tracks the particles of each recording, cuts the tracks at each play into displacement samples
and fits the plate model (``chladni track`` + ``chladni samples`` + ``chladni fit``). One recording is tracked in
this process (``jobs`` worker processes for the detection); several are tracked and sampled on Dask, one task per
recording (a local cluster of ``jobs`` workers or the workers of ``scheduler``), their samples pooled into one
model with every recording in its provenance, and :func:`~chladni_models.fitting.batch.departures` says how far
each recording's samples depart from the pooled model. :func:`summary_paragraph` is the paragraph that
``chladni fit-video`` prints at the end.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import provenance
from chladni_models.fitting.fitter import PlateFitter
from chladni_models.plates.model import PlateModel

__all__ = ["VideoFit", "fit_video", "summary_paragraph"]

logger = logging.getLogger(__name__)


@dataclass
class VideoFit:
    """What :func:`fit_video` made.

    Attributes
    ----------
    fitter : PlateFitter
        The fitted fitter (its ``counts_``, ``spans_``, ``unfitted_notes_``).
    model : PlateModel
        The plate model.
    samples : DataFrame
        The samples table (pooled over the recordings), and ``samples_meta`` its metadata.
    tracks : DataFrame or None
        The tracks table when asked for (``keep_tracks``), and ``tracks_meta`` its metadata.
    departures : DataFrame or None
        Several recordings: one row per recording (``recording, samples, residual_ratio, bias_mm, notes``).
    """

    fitter: PlateFitter
    model: PlateModel
    samples: pd.DataFrame
    samples_meta: dict[str, Any]
    tracks: pd.DataFrame | None = None
    tracks_meta: dict[str, Any] | None = None
    departures: pd.DataFrame | None = None


def fit_video(recordings: Sequence[str | os.PathLike[str]], *, fitter: PlateFitter | None = None,
              keep_tracks: bool = False, jobs: int = 1, scheduler: str | None = None, progress: bool = False,
              producer: str = "chladni fit-video") -> VideoFit:
    """Track, cut and fit recordings of one plate into a plate model.

    Parameters
    ----------
    recordings : sequence of paths
        Recording folders of one plate, or folders of them (:func:`~chladni_models.fitting.batch.expand_recordings`).
    fitter : PlateFitter, optional
        The fit's settings (default ``PlateFitter(span="auto")``: a recording's data budget varies, and balls
        gather on the nodal lines).
    keep_tracks : bool
        Keep the tracks table in the result (hundreds of MB on a full recording).
    jobs : int
        Worker processes of one recording's detection, or Dask workers of a local cluster for several.
    scheduler : str, optional
        Several recordings: the address of a Dask scheduler whose workers track them.
    progress : bool
        Progress bars on stderr.
    producer : str
        The producer named in the model's provenance.

    Raises
    ------
    InputError
        A missing or broken recording, recordings of different plates or of one name (checked before any is
        tracked).
    """
    from chladni_models.fitting.batch import expand_recordings

    fitter = PlateFitter(span="auto") if fitter is None else fitter
    fitter.check_params()
    folders = expand_recordings(recordings)
    if len(folders) == 1:
        return _one(folders[0], fitter, keep_tracks, jobs, progress, producer)
    return _several(folders, fitter, keep_tracks, jobs, scheduler, progress, producer)


def _one(recording: Any, fitter: PlateFitter, keep_tracks: bool, jobs: int, progress: bool,
         producer: str) -> VideoFit:
    from chladni_models.core.progress import progress_bar
    from chladni_models.fitting.samples import extract_samples
    from chladni_models.tracking import track_recording

    # One line for the stages: sample extraction has no bar of its own and takes seconds on a full recording.
    with progress_bar(total=3, desc="fit-video", disable=None if progress else True, leave=False,
              bar_format="{desc}: {n_fmt}/{total_fmt} stages [{elapsed}{postfix}]") as stages:
        stages.set_postfix_str("tracking")
        tracks, tracks_meta = track_recording(recording, jobs=jobs, progress=progress)
        stages.update()
        stages.set_postfix_str(f"samples from {len(tracks)} track rows")
        samples, samples_meta = extract_samples(tracks, recording)
        if not keep_tracks:
            del tracks  # not kept: hundreds of MB on a full recording, not needed by the fit
            tracks = None
        stages.update()
        samples_meta = dict(samples_meta)
        samples_meta.setdefault("provenance", provenance(f"{producer} (samples)", {},
                                                         upstream=[tracks_meta.get("provenance", {})]))
        stages.set_postfix_str(f"fitting {len(samples)} samples")
        fitter.fit(samples, samples_meta, source=str(recording), upstream=[samples_meta["provenance"]],
                   producer=producer)
        fitter.model_.provenance["parameters"]["recording"] = str(recording)
        model = fitter.to_model()
        stages.update()
    return VideoFit(fitter, model, samples, samples_meta, tracks, tracks_meta if keep_tracks else None)


def _several(recordings: list[Any], fitter: PlateFitter, keep_tracks: bool, jobs: int, scheduler: str | None,
             progress: bool, producer: str) -> VideoFit:
    from chladni_models.core.cluster import dask_client
    from chladni_models.core.tables import TRACKS, table_metadata
    from chladni_models.fitting.batch import check_same_plate, departures, pool_recordings, samples_batch
    from chladni_models.recordings.folder import open_recording

    # A missing or broken recording, or one of another plate, fails now, not after tracking the others.
    opened = [open_recording(r) for r in recordings]
    names = [r.name for r in opened]
    if len(set(names)) != len(names):
        raise InputError(None, f"recordings must have distinct names, got {names}")
    for path, rec in zip(recordings[1:], opened[1:], strict=True):
        check_same_plate(path, rec.plate_size_mm, rec.notes, recordings[0], opened[0].plate_size_mm, opened[0].notes)
    with dask_client(scheduler, min(jobs, len(recordings))) as client:
        parts = samples_batch(client, recordings, keep_tracks=keep_tracks, progress=progress)
    upstream = []
    for recording, (_samples, meta, _tracks, tracks_meta) in zip(recordings, parts, strict=True):
        meta.setdefault("provenance", provenance(f"{producer} (samples)", {"recording": str(recording)},
                                                 upstream=[tracks_meta.get("provenance", {})]))
        upstream.append(meta["provenance"])
    samples, pooled_meta = pool_recordings([(p[0], p[1]) for p in parts], [str(r) for r in recordings])
    counts = [p[1].get("counts", {}) for p in parts]
    totals = {k: sum(c.get(k, 0) for c in counts) for k in counts[0] if isinstance(counts[0][k], int)}
    samples_meta = {**parts[0][1], **pooled_meta, "counts": {"recordings": len(parts), **totals},
                    "counts_per_recording": counts,
                    "provenance": provenance(f"{producer} (samples)",
                                             {"recordings": [str(r) for r in recordings]}, upstream=upstream)}
    fitter.fit(samples, samples_meta, upstream=upstream, producer=producer)
    fitter.model_.provenance["parameters"]["recordings"] = [str(r) for r in recordings]
    model = fitter.to_model()
    away = departures(model, samples, min_samples=max(fitter.min_samples, 20))
    model.provenance["parameters"]["departures"] = away.to_dict(orient="records")
    tracks = tracks_meta = None
    if keep_tracks:
        tracks = pd.concat([p[2] for p in parts], ignore_index=True)
        metas = [p[3] for p in parts]
        plate = samples_meta["plate"]
        tracks_meta = table_metadata(TRACKS, plate_size_mm=(plate["width_mm"], plate["height_mm"]),
                                     counts=metas[0].get("counts"), provenance=provenance(
                                         f"{producer} (tracks)", {"recordings": [str(r) for r in recordings]},
                                         upstream=[m.get("provenance", {}) for m in metas]),
                                     recordings=[{k: m.get(k) for k in ("recording", "counts")} for m in metas])
    return VideoFit(fitter, model, samples, samples_meta, tracks, tracks_meta, away)


def summary_paragraph(fitter: PlateFitter, samples_counts: dict[str, Any], elapsed_s: float) -> str:
    """The end-of-run paragraph: samples per note, notes with little data, median fit error estimate."""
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
