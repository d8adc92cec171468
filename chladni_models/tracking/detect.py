"""Detecting the balls in frames: the detector for a set of parameters (by geometry where a ring profile was
learnt, :mod:`.geometry`; else the centroid, :mod:`.detection`), one frame, or every frame of a recording in
parallel chunks (worker processes run :func:`_detect_chunk`, which must stay at module level to be picklable).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.recordings.folder import Recording
from chladni_models.tracking.detection import DetectionParameters, _Detector, _plate_mask
from chladni_models.tracking.geometry import GeometryDetector

__all__ = ["detect_frame", "detect_frames", "make_detector"]

logger = logging.getLogger(__name__)

_DET_COLUMNS = ["frame", "x_px", "y_px", "mass", "size"]


def make_detector(p: DetectionParameters, mask: np.ndarray | None = None,
                  roi: tuple[slice, slice] | None = None) -> Any:
    """The frame detector for resolved parameters: by geometry where a profile was learnt, else the centroid."""
    if p.geometry:
        return GeometryDetector(p, mask, roi)
    return _Detector(p, mask, roi)


def detect_frame(image: np.ndarray, params: DetectionParameters) -> pd.DataFrame:
    """Detect the balls in one grayscale frame.

    Parameters
    ----------
    image : array (height, width)
        8-bit (or float) grayscale frame.
    params : DetectionParameters
        With ``threshold`` and ``min_mass`` set (see :func:`calibrate`).

    Returns
    -------
    DataFrame
        Columns ``x_px, y_px, mass, size`` (size: radius of gyration, px).
    """
    x, y, mass, size, _ = make_detector(params.resolved()).detect(image)
    return pd.DataFrame({"x_px": x, "y_px": y, "mass": mass, "size": size})


def _detect_chunk(args: tuple) -> tuple[pd.DataFrame, list[int], list[int]]:
    """Worker: detect the balls in frames ``start .. stop - 1`` of a recording (runs in a subprocess)."""
    recording, p, start, stop = args
    mask, roi = _plate_mask(recording, p)
    det = make_detector(p, mask, roi)
    parts = []
    damaged = []
    for k, image in recording.frames.iter_frames(start, stop):
        if image is None:
            damaged.append(k)
            continue
        x, y, mass, size, _ = det.detect(image)
        parts.append((k, x, y, mass, size))
    if parts:
        n = np.array([len(v[1]) for v in parts])
        frame = pd.DataFrame({
            "frame": np.repeat(np.array([v[0] for v in parts], np.int64), n),
            "x_px": np.concatenate([v[1] for v in parts]), "y_px": np.concatenate([v[2] for v in parts]),
            "mass": np.concatenate([v[3] for v in parts]), "size": np.concatenate([v[4] for v in parts])})
        empty = [v[0] for v in parts if len(v[1]) == 0]
    else:
        frame = pd.DataFrame({c: np.empty(0, np.int64 if c == "frame" else float) for c in _DET_COLUMNS})
        empty = []
    return frame, sorted(damaged), empty


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)


def detect_frames(recording: Recording, params: DetectionParameters, *, frames: list[int] | None = None,
                  jobs: int = 1, progress: bool = True) -> tuple[pd.DataFrame, list[int], list[int]]:
    """Detect the balls in every frame of a recording (or the listed frames), in parallel chunks.

    Returns
    -------
    detections : DataFrame
        ``frame, x_px, y_px, mass, size``.
    damaged : list of int
        Frames that could not be decoded.
    empty : list of int
        Frames without any ball.
    """
    from chladni_models.core.progress import progress_bar

    n = recording.frames.n_frames
    ranges: list[tuple[int, int]]
    if frames is not None:
        ranges = [(k, k + 1) for k in frames]
    else:
        chunk = max(64, min(1000, math.ceil(n / max(1, 4 * jobs))))
        ranges = [(a, min(n, a + chunk)) for a in range(0, n, chunk)]
    tasks = [(recording, params, a, b) for a, b in ranges]
    results = []
    bar = progress_bar(total=sum(b - a for a, b in ranges), desc=f"track {recording.name}", unit="frame",
               disable=None if progress else True, leave=False)
    if jobs > 1 and len(tasks) > 1:
        from chladni_models.core.workers import process_pool

        # Not fork: OpenCV's thread pool in this process would deadlock the children. The fork server
        # imports the package once and forks the workers from that clean process.
        with process_pool(min(jobs, len(tasks)), "forkserver", initializer=_worker_init,
                          preload=["chladni_models.tracking"]) as pool:
            for (a, b), res in zip(ranges, pool.imap(_detect_chunk, tasks), strict=True):
                results.append(res)
                bar.update(b - a)
    else:
        for (a, b), task in zip(ranges, tasks, strict=True):
            results.append(_detect_chunk(task))
            bar.update(b - a)
    bar.close()
    det = pd.concat([r[0] for r in results], ignore_index=True)
    damaged = sorted(k for r in results for k in r[1])
    empty = sorted(k for r in results for k in r[2])
    return det, damaged, empty
