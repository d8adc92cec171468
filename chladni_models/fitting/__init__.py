"""Stage 2: from tracks to a plate model: displacement samples cut at each play, robust LOESS fields per
note, batches of recordings, and the lab's one command.

:mod:`.samples` (tracks to per-play samples), :mod:`.loess` (the LOESS engine), :mod:`.fitter`
(:class:`PlateFitter`), :mod:`.synthetic` (samples drawn from a known model), :mod:`.batch` (several
recordings: tracked, cut and pooled on Dask) and :mod:`.video` (:func:`fit_video`: recordings to a plate
model in one call).
"""

from __future__ import annotations

from .batch import check_same_plate, departures, expand_recordings, pool_recordings, samples_batch, track_batch
from .fitter import InvalidParameterError, NotFittedError, PlateFitter
from .loess import (
    AUTO_SPANS,
    ROBUST_CUTOFF,
    FitSettings,
    NoteFit,
    engine_version,
    fit_note,
    loess_fit,
    loess_predict,
    skmisc_points,
)
from .samples import (
    SAMPLE_COLUMNS,
    STILL_MM,
    STILL_PLAYS,
    displacement_errors,
    extract_samples,
    pool_samples,
    samples_from_recording,
    stuck_particles,
)
from .synthetic import SAMPLES_TABLE_COLUMNS, draw_samples, samples_metadata
from .video import VideoFit, fit_video, summary_paragraph

__all__ = [
    "AUTO_SPANS",
    "ROBUST_CUTOFF",
    "SAMPLES_TABLE_COLUMNS",
    "SAMPLE_COLUMNS",
    "STILL_MM",
    "STILL_PLAYS",
    "FitSettings",
    "InvalidParameterError",
    "NotFittedError",
    "NoteFit",
    "PlateFitter",
    "VideoFit",
    "check_same_plate",
    "departures",
    "displacement_errors",
    "draw_samples",
    "engine_version",
    "expand_recordings",
    "extract_samples",
    "fit_note",
    "fit_video",
    "loess_fit",
    "loess_predict",
    "pool_recordings",
    "pool_samples",
    "samples_batch",
    "samples_from_recording",
    "samples_metadata",
    "skmisc_points",
    "stuck_particles",
    "summary_paragraph",
    "track_batch",
]
