"""Batches of recordings on the sweep's engine: tracking, samples and the pooled fit over several recordings.

:func:`expand_recordings` turns the paths given (recording folders, or folders of them) into recording folders;
:func:`track_batch` and :func:`samples_batch` run one task per recording on a Dask client
(:func:`~chladni_models.core.cluster.dask_client`: a local cluster or a scheduler's workers), each recording
tracked with one process (the batch's parallelism is over recordings); :func:`pool_recordings` pools the samples
of several recordings of one plate (they must agree on the plate and the notes) and :func:`departures` says per
recording how far its samples depart from a plate model fitted to the pool.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError

__all__ = ["check_same_plate", "departures", "expand_recordings", "pool_recordings", "samples_batch", "track_batch"]

logger = logging.getLogger(__name__)


def _is_recording(folder: Path) -> bool:
    """A recording folder has its recording.json, a plays table or image pairs (see docs/recording-format.md)."""
    return (folder / "recording.json").is_file() or (folder / "plays.csv").is_file() or \
        any(folder.glob("*_in.*"))


def expand_recordings(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The recording folders named by ``paths``: a recording folder as it is, a folder of recordings as its
    recording sub-folders (sorted by name); anything else as it is (opening it names the problem).

    Raises
    ------
    InputError
        A folder that is neither a recording nor holds one, or a recording named twice.
    """
    out: list[Path] = []
    for given in paths:
        path = Path(given)
        if path.is_dir() and not _is_recording(path):
            inside = sorted(p for p in path.iterdir() if p.is_dir() and _is_recording(p))
            if not inside:
                raise InputError(path, "is neither a recording folder nor a folder of recordings")
            out.extend(inside)
        else:
            out.append(path)
    seen: dict[str, Path] = {}
    for path in out:
        key = os.path.realpath(path)
        if key in seen:
            raise InputError(path, "is given twice")
        seen[key] = path
    return out


def _track_one(job: tuple[str, Any, Any]) -> tuple[pd.DataFrame, dict[str, Any]]:
    from chladni_models.recordings.folder import open_recording
    from chladni_models.tracking import track

    path, corners_px, plate_size_mm = job
    return track(open_recording(path, corners_px=corners_px, plate_size_mm=plate_size_mm), jobs=1, progress=False)


def track_batch(client: Any, recordings: Sequence[str | os.PathLike[str]], *, corners_px: Any = None,
                plate_size_mm: tuple[float, float] | None = None,
                progress: bool = False) -> list[tuple[pd.DataFrame, dict[str, Any]]]:
    """``chladni_models.tracking.track`` of each recording, one task per recording on ``client``; in order.

    Raises
    ------
    InputError
        The first recording that cannot be tracked.
    """
    from chladni_models.core.cluster import map_ordered

    jobs = [(str(Path(r).resolve()), corners_px, plate_size_mm) for r in recordings]
    return map_ordered(client, _track_one, jobs, progress=progress, desc="track", unit="recording")


def _samples_one(job: tuple[str, bool]) -> tuple[pd.DataFrame, dict[str, Any], pd.DataFrame | None, dict[str, Any]]:
    from chladni_models.fitting.samples import extract_samples
    from chladni_models.tracking import track_recording

    path, keep_tracks = job
    tracks, tracks_meta = track_recording(path, jobs=1, progress=False)
    samples, samples_meta = extract_samples(tracks, path)
    return samples, dict(samples_meta), (tracks if keep_tracks else None), tracks_meta


def samples_batch(client: Any, recordings: Sequence[str | os.PathLike[str]], *, keep_tracks: bool = False,
                  progress: bool = False) -> list[tuple[pd.DataFrame, dict[str, Any], pd.DataFrame | None,
                                                        dict[str, Any]]]:
    """Track each recording and extract its samples, one task per recording on ``client``; in order, each
    ``(samples, samples metadata, tracks or None, tracks metadata)`` (tracks only with ``keep_tracks``: they
    are large, and the fit does not need them).

    Raises
    ------
    InputError
        The first recording that cannot be tracked or sampled.
    """
    from chladni_models.core.cluster import map_ordered

    jobs = [(str(Path(r).resolve()), keep_tracks) for r in recordings]
    return map_ordered(client, _samples_one, jobs, progress=progress, desc="track + samples", unit="recording")


def check_same_plate(name: str | os.PathLike[str], plate: Any, notes: Any, first: str | os.PathLike[str],
                     first_plate: Any, first_notes: Any) -> None:
    """Refuse to pool recording ``name`` with ``first`` unless they have the same plate size and notes (index, name
    and frequency; amplitudes and play durations may differ).

    Raises
    ------
    InputError
        Naming ``name``.
    """
    def identity(table: Any) -> list[tuple]:
        frame = pd.DataFrame(table)
        if frame.empty:
            return []
        return [(int(n), str(m), round(float(f), 6)) for n, m, f in frame[["note", "name", "frequency_hz"]].to_numpy()]

    if plate != first_plate:
        raise InputError(name, f"its plate size differs from that of {first}: pool recordings of one plate")
    if identity(notes) != identity(first_notes):
        raise InputError(name, f"its note table differs from that of {first}: pool recordings of one plate")


def pool_recordings(parts: Sequence[tuple[pd.DataFrame, dict[str, Any]]],
                    names: Sequence[str | os.PathLike[str]]) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Pool the samples of several recordings of one plate: the rows of each in order, the plate and notes they
    share (what :meth:`~chladni_models.fitting.fitter.PlateFitter.fit` reads).

    Raises
    ------
    InputError
        Naming the recording whose plate size or note table differs from the first's, or a recording name
        (``recording`` column) shared by two recordings.
    """
    first = parts[0][1]
    recordings: dict[str, str | os.PathLike[str]] = {}
    for (frame, meta), name in zip(parts, names, strict=True):
        check_same_plate(name, meta.get("plate"), meta.get("notes") or [], names[0], first.get("plate"),
                         first.get("notes") or [])
        for rec in pd.unique(frame["recording"]) if "recording" in frame.columns else ():
            if rec in recordings:
                raise InputError(name, f"has the recording name {rec!r} of {recordings[rec]} as well: rename one")
            recordings[rec] = name
    pooled = pd.concat([frame for frame, _ in parts], ignore_index=True)
    return pooled, {k: first[k] for k in ("plate", "notes") if k in first}


def departures(model: Any, samples: pd.DataFrame, min_samples: int = 20) -> pd.DataFrame:
    """How far each recording's samples depart from ``model`` (fitted to the pool of them), per recording.

    Columns: ``recording``, ``samples``, ``residual_ratio`` (RMS of the samples' displacement minus the model's
    mean field at their positions, over the RMS of the model's noise there: about the same for recordings the
    pool describes alike, more for one that departs), ``bias_mm`` (median over notes of the length of the mean residual,
    mm: a systematic offset) and ``notes`` (notes with at least ``min_samples`` of the recording's samples in
    the model's support, over which the two are taken).
    """
    rows = []
    for name, part in samples.groupby("recording", sort=False):
        num = den = 0.0
        biases = []
        used = 0
        for note, group in part.groupby("note"):
            xy = group[["x_mm", "y_mm"]].to_numpy(float)
            mean = np.asarray(model.displacement(int(note), xy), float).reshape(-1, 2)
            std = np.asarray(model.noise_std(int(note), xy), float).reshape(-1, 2)
            residual = group[["dx_mm", "dy_mm"]].to_numpy(float) - mean
            ok = np.isfinite(residual).all(axis=1) & np.isfinite(std).all(axis=1)
            if ok.sum() < min_samples:
                continue
            used += 1
            num += float(np.sum(residual[ok] ** 2))
            den += float(np.sum(std[ok] ** 2))
            biases.append(float(np.hypot(*residual[ok].mean(axis=0))))
        rows.append({"recording": name, "samples": len(part),
                     "residual_ratio": float(np.sqrt(num / den)) if den > 0 else float("nan"),
                     "bias_mm": float(np.median(biases)) if biases else float("nan"), "notes": used})
    return pd.DataFrame(rows, columns=["recording", "samples", "residual_ratio", "bias_mm", "notes"])
