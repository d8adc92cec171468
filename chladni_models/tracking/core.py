"""Tracking of a recording: calibration, detection in every frame, linking, and the tracks table.

Functions
---------
track
    Detect and link the balls of an opened :class:`~chladni_models.recordings.folder.Recording`.
track_recording
    The same for a recording folder, with the provenance of the result.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import provenance
from chladni_models.core.tables import TRACKS, table_metadata
from chladni_models.recordings.folder import Recording, open_recording
from chladni_models.recordings.homography import px_to_mm
from chladni_models.tracking.calibration import calibrate
from chladni_models.tracking.detect import detect_frames
from chladni_models.tracking.detection import DetectionParameters, _plate_mask, detection_parameters
from chladni_models.tracking.linking import link_pairs, link_video

__all__ = ["TRACK_COLUMNS", "track", "track_recording"]

logger = logging.getLogger(__name__)

#: Columns of the tracks table, in order (an alias of ``chladni_models.core.tables.TRACKS.columns``, kept for old
#: imports).
TRACK_COLUMNS = list(TRACKS.columns)


def track(recording: Recording, *, jobs: int = 1, progress: bool = True,
          search_range_mm: float | None = None, max_step_mm: float = 4.0,
          detection: DetectionParameters | None = None) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Detect and link the balls of an opened recording.

    Parameters
    ----------
    recording : Recording
        From :func:`chladni_models.recordings.folder.open_recording`.
    jobs : int
        Worker processes for detection (frame chunks are spread over them).
    progress : bool
        Progress bar on stderr.
    search_range_mm : float, optional
        Largest motion of a ball between two consecutive video frames; default: 0.6 diameters.
    max_step_mm : float
        Largest motion of a ball during one play (image pairs only).
    detection : DetectionParameters, optional
        Override the automatic detection parameters.

    Returns
    -------
    tracks : DataFrame
        Columns :data:`TRACK_COLUMNS`, sorted by frame then particle.
    metadata : dict
        ``table, columns, plate, counts, recording, detection, linking, damaged_frames, empty_frames`` (the
        provenance is added by :func:`track_recording` and ``chladni track``).

    Raises
    ------
    InputError
        For a truncated video (its last frames do not decode) or a recording in which no ball is found.
    """
    p = detection.resolved() if detection is not None else detection_parameters(recording)
    mask, roi = _plate_mask(recording, p)
    # Calibrate on a few frames spread over the recording (the first one that decodes at least).
    n = recording.frames.n_frames
    probe_frames = sorted({0, n // 3, (2 * n) // 3, n - 1}) if recording.layout == "video" \
        else list(range(0, min(n, 6), 1))
    images = [img for _, img in ((k, next(iter(recording.frames.iter_frames(k, k + 1)))[1]) for k in probe_frames)
              if img is not None]
    if not images:
        raise InputError(recording.frames.path, "unreadable frames (none of the probed frames decodes)")
    if detection is None or not (detection.threshold and detection.min_mass):
        p = calibrate(images, p, mask, roi)
    det, damaged, empty = detect_frames(recording, p, jobs=jobs, progress=progress)
    if damaged:
        tail = 0
        while tail < len(damaged) and damaged[-1 - tail] == n - 1 - tail:
            tail += 1
        last_needed = int(recording.plays["end_frame"].max()) if len(recording.plays) else -1
        if tail and recording.frames.kind == "video" and (tail > 2 or n - tail <= last_needed):
            # A container may over-state its frame count by a frame or two; more, or plays reaching into the
            # frames that do not decode, is a truncated file.
            raise InputError(recording.frames.path, f"truncated video: the container declares {n} frames but "
                                                    f"the last {tail} do not decode (plays need frames up to "
                                                    f"{last_needed})")
        logger.warning("%s: %d damaged frame(s) skipped: %s", recording.name, len(damaged),
                       _frame_list(damaged))
    if det.empty:
        raise InputError(recording.frames.path, "no particles found in any frame (check particle_diameter_mm, "
                                                "particle_polarity and the plate corners)")
    if empty:
        logger.warning("%s: %d frame(s) without any particle skipped: %s", recording.name, len(empty),
                       _frame_list(empty))
    if recording.layout == "pairs":
        linked = link_pairs(det, max_step_mm * recording.px_per_mm)
        linking = {"method": "predictive Hungarian per image pair", "max_step_mm": max_step_mm}
    else:
        sr_mm = search_range_mm if search_range_mm is not None else 0.6 * recording.particle_diameter_mm
        linked = link_video(det, sr_mm * recording.px_per_mm)
        linking = {"method": "nearest neighbour with subnetwork assignment", "search_range_mm": sr_mm,
                   "memory": 3}
    xy_mm = px_to_mm(recording.h_px_to_mm, linked[["x_px", "y_px"]].to_numpy())
    tracks = pd.DataFrame({
        "frame": linked["frame"].to_numpy(np.int64), "particle": linked["particle"].to_numpy(np.int64),
        "x_px": linked["x_px"].to_numpy(float), "y_px": linked["y_px"].to_numpy(float),
        "x_mm": xy_mm[:, 0], "y_mm": xy_mm[:, 1], "mass": linked["mass"].to_numpy(float),
        "size": linked["size"].to_numpy(float)})
    tracks["recording"] = recording.name
    tracks = tracks.sort_values(["frame", "particle"], kind="stable").reset_index(drop=True)
    counts = {"frames": int(n), "detections": len(tracks), "particles": int(tracks["particle"].nunique()),
              "damaged_frames": len(damaged), "empty_frames": len(empty),
              "median_per_frame": float(tracks.groupby("frame").size().median())}
    metadata = table_metadata(
        TRACKS, plate_size_mm=recording.plate_size_mm, counts=counts, recording=recording.metadata(),
        detection={k: (float(v) if isinstance(v, float | int) and not isinstance(v, bool) else v)
                   for k, v in asdict(p).items()},
        linking=linking, damaged_frames=damaged, empty_frames=empty)
    return tracks, metadata


def _frame_list(frames: list[int], limit: int = 20) -> str:
    text = ", ".join(str(k) for k in frames[:limit])
    return text + (f" ... ({len(frames) - limit} more)" if len(frames) > limit else "")


def track_recording(recording_dir: str | os.PathLike[str], *, jobs: int = 1,
                    progress: bool = True) -> tuple[pd.DataFrame, dict]:
    """Track the balls of a recording folder: sub-pixel detection in every frame, then linking.

    Parameters
    ----------
    recording_dir : path-like
        A recording folder (video or image pairs layout, see ``docs/recording-format.md``).
    jobs : int
        Worker processes for detection.
    progress : bool
        Progress bar on stderr.

    Returns
    -------
    tracks : DataFrame
        The tracks table (:data:`chladni_models.core.tables.TRACKS`): ``frame, particle, x_px, y_px, x_mm, y_mm, mass,
        size, recording``.
    metadata : dict
        ``{"table": "tracks", "columns", "plate": {"width_mm", "height_mm"}, "counts", "recording": {...},
        "detection", "linking", "damaged_frames", "empty_frames", "provenance"}``.

    Raises
    ------
    InputError
        For a recording that cannot be read or is inconsistent.
    """
    recording = open_recording(recording_dir)
    tracks, metadata = track(recording, jobs=jobs, progress=progress)
    metadata["provenance"] = provenance("chladni_models.tracking.track_recording",
                                        {"recording_dir": str(recording_dir), "jobs": jobs,
                                         "detection": metadata["detection"], "linking": metadata["linking"]},
                                        sources=[*recording.sources, *_frame_sources(recording)])
    return tracks, metadata


def _frame_sources(recording: Recording) -> list[Path]:
    """The video file (image sequences and pairs are too many files to hash; their folder is recorded)."""
    return [recording.frames.path] if recording.frames.kind == "video" else []
