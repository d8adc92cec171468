"""Per-play displacement samples: where each ball was before a play and how far it moved.

One sample per (play, ball seen both before and after the play). The position before the play is the ball's
mean position over the silent frames that lead up to ``start_frame`` (frames from the previous play's
``end_frame`` on, where the ball sits within ``rest_tolerance_px`` of its place at ``start_frame``), and the
position after is the same over the silent frames from ``end_frame`` up to the next play's
``start_frame``: averaging the frames where a ball rests lowers the localisation noise. For image pairs
there is one image on each side.

Plays touched by a damaged frame (a frame between ``start_frame`` and ``end_frame`` without any detection,
e.g. one that did not decode) are dropped and counted.

A track that sits still through many plays of different notes is not a ball that the plate moves: a dust speck
the detector took for a ball, or a ball stuck to the plate. Either would add a false zero displacement to every
note's field, so its samples are dropped, and the tracks are counted (``stuck_particles``) and logged.
"""

from __future__ import annotations

import logging
import numbers
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.tables import SAMPLES, TRACKS, normalise_notes, read_table, table_metadata
from chladni_models.recordings.folder import Recording, open_recording

__all__ = ["SAMPLE_COLUMNS", "STILL_MM", "STILL_PLAYS", "displacement_errors", "extract_samples", "pool_samples",
           "samples_from_recording", "stuck_particles"]

logger = logging.getLogger(__name__)

#: Columns of the samples table, in order (an alias of ``chladni_models.core.tables.SAMPLES.columns``, kept for old
#: imports).
SAMPLE_COLUMNS = list(SAMPLES.columns)

#: A track is stuck (dust, or a ball stuck to the plate) when it moves less than this in every play, mm ...
STILL_MM = 0.02
#: ... over at least this many plays of at least this many distinct notes.
STILL_PLAYS = 6


def stuck_particles(samples: pd.DataFrame, *, still_mm: float = STILL_MM, min_plays: int = STILL_PLAYS) -> np.ndarray:
    """Particles that never move: at most ``still_mm`` in every one of at least ``min_plays`` plays of at least
    ``min_plays`` distinct notes (a free ball is moved by most notes; localisation noise is a few um).

    Parameters
    ----------
    samples : DataFrame
        Samples table (``particle, note, dx_mm, dy_mm``).

    Returns
    -------
    array of int
        The stuck particles' ids, sorted.
    """
    if samples.empty:
        return np.empty(0, np.int64)
    step = np.hypot(samples["dx_mm"].to_numpy(float), samples["dy_mm"].to_numpy(float))
    g = pd.DataFrame({"particle": samples["particle"].to_numpy(), "note": samples["note"].to_numpy(),
                      "step": step}).groupby("particle")
    per = pd.DataFrame({"plays": g.size(), "notes": g["note"].nunique(), "largest": g["step"].max()})
    stuck = per[(per["plays"] >= min_plays) & (per["notes"] >= min_plays) & (per["largest"] <= still_mm)]
    return np.sort(stuck.index.to_numpy(np.int64))


def _rest_means(tracks: pd.DataFrame, anchor: int, window: tuple[int, int], tol_px: float) -> pd.DataFrame:
    """Mean mm position per particle over the frames of ``window`` (inclusive) where it rests near its place
    at frame ``anchor``; only particles present at ``anchor``."""
    at = tracks[tracks["frame"] == anchor]
    if at.empty:
        return pd.DataFrame(columns=["particle", "x_mm", "y_mm"])
    lo, hi = window
    near = tracks[(tracks["frame"] >= lo) & (tracks["frame"] <= hi) & tracks["particle"].isin(at["particle"])]
    ref = at.set_index("particle")[["x_px", "y_px"]]
    refx = ref["x_px"].reindex(near["particle"]).to_numpy()
    refy = ref["y_px"].reindex(near["particle"]).to_numpy()
    still = np.hypot(near["x_px"].to_numpy() - refx, near["y_px"].to_numpy() - refy) <= tol_px
    means = near[still].groupby("particle")[["x_mm", "y_mm"]].mean()
    return means.reset_index()


def _check_positions(tracks: pd.DataFrame, source: str | os.PathLike[str] | None) -> None:
    """Every frame and particle of the tracks is a whole number and every position a finite one; else an
    InputError naming the column, row, frame and particle."""
    def first_bad(column: str, whole: bool) -> tuple[int, int, str] | None:
        """The first bad row of ``column`` (its position), how many more, and the value as written."""
        values = pd.to_numeric(tracks[column], errors="coerce").to_numpy(float)
        bad = ~np.isfinite(values) | ((values != np.round(values)) | (values < 0) if whole else False)
        if not bad.any():
            return None
        row = int(np.flatnonzero(bad)[0])
        given = tracks[column].iloc[row]
        return row, int(bad.sum()) - 1, f"{float(given):g}" if isinstance(given, numbers.Real) else repr(given)

    for column in ("frame", "particle", "x_px", "y_px", "x_mm", "y_mm"):
        whole = column in ("frame", "particle")
        found = first_bad(column, whole)
        if found is None:
            continue
        row, more, text = found
        others = f" and {more} other row(s)" if more else ""
        if whole:
            raise InputError(source, f"tracks column {column} holds {text} at row {tracks.index[row]}{others}: "
                                     "frames and particles must be whole numbers of 0 or more")
        # The index label is the row in the file even after rows of other recordings were left out.
        raise InputError(source, f"tracks column {column} holds {text} at row {tracks.index[row]} (frame "
                                 f"{tracks['frame'].iloc[row]}, particle {tracks['particle'].iloc[row]}){others}: "
                                 "positions must be finite numbers, not NaN or infinite")


def samples_from_recording(tracks: pd.DataFrame, recording: Recording, *, average_rest: bool = True,
                           rest_tolerance_px: float = 0.5, tracks_source: str | os.PathLike[str] | None = None,
                           still_mm: float = STILL_MM, still_plays: int = STILL_PLAYS
                           ) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Build the samples table from tracks of an opened recording.

    Parameters
    ----------
    tracks : DataFrame
        Tracks table (at least ``frame, particle, x_px, y_px, x_mm, y_mm``); rows of other recordings (by the
        ``recording`` column) are ignored.
    recording : Recording
        The recording whose plays define the samples.
    average_rest : bool
        Average each position over the silent frames where the ball rests (else: the single frames
        ``start_frame`` and ``end_frame``).
    rest_tolerance_px : float
        How far (px) from its place at ``start_frame`` / ``end_frame`` a ball may be in a silent frame that
        is averaged.
    tracks_source : path-like, optional
        The file ``tracks`` was read from, named in the messages about them.
    still_mm, still_plays : float, int
        A track that moves at most ``still_mm`` in each of ``still_plays`` or more plays (of as many notes) is
        dust or a stuck ball (:func:`stuck_particles`): its samples are dropped; ``still_plays=0`` keeps all.

    Returns
    -------
    samples : DataFrame
        Columns :data:`SAMPLE_COLUMNS`, sorted by play then particle.
    metadata : dict
        ``table, plate, notes, counts`` (``plays``, ``plays_damaged``, ``plays_kept``, ``before``: balls seen at
        the start of a kept play, ``lost``: seen before but not after (left the plate or lost by the tracker),
        ``appeared``: seen after but not before, ``stuck_particles`` and ``stuck_samples``: tracks that never
        moved and their dropped samples, ``kept``: samples), ``recording``, ``stillness``.
    """
    required = list(TRACKS.required)
    missing = [c for c in required if c not in tracks.columns]
    if missing:
        raise InputError(tracks_source, f"tracks lack column(s) {', '.join(missing)}")
    if "recording" in tracks.columns and tracks["recording"].nunique() > 1:
        tracks = tracks[tracks["recording"] == recording.name]
        if tracks.empty:
            raise InputError(recording.path, f"the tracks hold no rows of recording {recording.name!r}")
    cols = tracks[required]
    _check_positions(cols, tracks_source)
    tracks = cols.sort_values("frame", kind="stable")
    frame_col = tracks["frame"].to_numpy()
    present = np.unique(frame_col)
    plays = recording.plays.sort_values("start_frame").reset_index(drop=True)
    starts = plays["start_frame"].to_numpy()
    ends = plays["end_frame"].to_numpy()
    n_frames = recording.frames.n_frames
    parts = []
    counts = {"plays": len(plays), "plays_damaged": 0, "plays_kept": 0, "before": 0, "lost": 0, "appeared": 0,
              "kept": 0}
    damaged_plays = []
    by_frame = dict(tuple(tracks.groupby("frame", sort=False)))
    for k, row in plays.iterrows():
        s, e = int(row["start_frame"]), int(row["end_frame"])
        # The play's frames must all hold detections (a frame without any was damaged or blank).
        n_in = np.searchsorted(present, e, side="right") - np.searchsorted(present, s, side="left")
        if n_in != e - s + 1:
            counts["plays_damaged"] += 1
            damaged_plays.append(int(row["play"]))
            continue
        if recording.layout == "pairs" or not average_rest:
            before = by_frame[s][["particle", "x_mm", "y_mm"]]
            after = by_frame[e][["particle", "x_mm", "y_mm"]]
        else:
            prev_end = int(ends[k - 1]) if k > 0 else 0
            next_start = int(starts[k + 1]) if k + 1 < len(plays) else n_frames - 1
            lo = max(prev_end, s - 10)
            hi = min(next_start, e + 10)
            a, b = np.searchsorted(frame_col, [lo, hi + 1])
            window = tracks.iloc[a:b]
            before = _rest_means(window, s, (lo, s), rest_tolerance_px)
            after = _rest_means(window, e, (e, hi), rest_tolerance_px)
        merged = before.merge(after, on="particle", suffixes=("_0", "_1"))
        counts["plays_kept"] += 1
        counts["before"] += len(before)
        counts["lost"] += len(before) - len(merged)
        counts["appeared"] += len(after) - len(merged)
        if merged.empty:
            continue
        parts.append(pd.DataFrame({
            "note": np.full(len(merged), int(row["note"]), np.int64),
            "frequency_hz": np.full(len(merged), float(row["frequency_hz"])),
            "x_mm": merged["x_mm_0"].to_numpy(float), "y_mm": merged["y_mm_0"].to_numpy(float),
            "dx_mm": (merged["x_mm_1"] - merged["x_mm_0"]).to_numpy(float),
            "dy_mm": (merged["y_mm_1"] - merged["y_mm_0"]).to_numpy(float),
            "play": np.full(len(merged), int(row["play"]), np.int64),
            "particle": merged["particle"].to_numpy(np.int64)}))
    if parts:
        samples = pd.concat(parts, ignore_index=True)
    else:
        samples = pd.DataFrame({c: np.empty(0) for c in SAMPLE_COLUMNS if c != "recording"})
    stuck = stuck_particles(samples, still_mm=still_mm, min_plays=still_plays) if still_plays else np.empty(0)
    counts["stuck_particles"] = len(stuck)
    counts["stuck_samples"] = 0
    if len(stuck):
        drop = samples["particle"].isin(stuck).to_numpy()
        counts["stuck_samples"] = int(drop.sum())
        samples = samples[~drop]
        logger.warning("%s: %d track(s) never moved in %d or more plays (dust or stuck balls): their %d samples "
                       "dropped (particles %s)", recording.name, len(stuck), still_plays, counts["stuck_samples"],
                       stuck[:20].tolist())
    samples["recording"] = recording.name
    samples = samples[SAMPLE_COLUMNS].sort_values(["play", "particle"], kind="stable").reset_index(drop=True)
    counts["kept"] = len(samples)
    if damaged_plays:
        logger.warning("%s: %d play(s) touched by damaged frames dropped: %s", recording.name,
                       len(damaged_plays), damaged_plays[:20])
    metadata = table_metadata(SAMPLES, plate_size_mm=recording.plate_size_mm, notes=_played_notes(recording),
                              counts=counts, damaged_plays=damaged_plays, recording=recording.name,
                              averaging={"average_rest": average_rest, "rest_tolerance_px": rest_tolerance_px},
                              stillness={"still_mm": still_mm, "still_plays": still_plays,
                                         "stuck_particles": stuck.tolist()})
    return samples, metadata


def _played_notes(recording: Recording) -> pd.DataFrame:
    """The recording's note table with amplitude and duration the median of its plays' where known."""
    notes = normalise_notes(recording.notes, recording.info_path)
    plays = recording.plays
    for col in ("amplitude", "duration_ms"):
        med = plays.groupby("note")[col].median()
        given = notes["note"].map(med)
        notes[col] = np.where(np.isfinite(given.to_numpy(float)), given.to_numpy(float), notes[col].to_numpy(float))
    return notes


def pool_samples(paths: Sequence[str | os.PathLike[str]]) -> tuple[pd.DataFrame, dict[str, Any], list[dict[str, Any]]]:
    """Read samples tables and pool them, checking that they agree on the plate and the notes.

    Parameters
    ----------
    paths : sequence of path-like
        Samples tables (:data:`chladni_models.core.tables.SAMPLES`; a table of another declared kind is refused).

    Returns
    -------
    samples : DataFrame
        The rows of every table, in order.
    metadata : dict
        ``plate`` and ``notes`` of the pool, where some table carries them (what :meth:`PlateFitter.fit` reads).
    upstream : list of dict
        The provenance of each table that carries one.

    Raises
    ------
    InputError
        An unreadable table, one of another kind or lacking a column, or tables whose plates or note tables
        differ.
    """
    if not paths:
        raise InputError(None, "no samples table given")
    frames, upstream = [], []
    plate = notes = None
    plate_from = notes_from = None
    for path in paths:
        frame, meta = read_table(path, SAMPLES)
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
    metadata: dict[str, Any] = {}
    if plate:
        metadata["plate"] = plate
    if notes:
        metadata["notes"] = notes
    return pooled, metadata, upstream


def extract_samples(tracks: pd.DataFrame, recording_dir: str | os.PathLike[str], *,
                    tracks_source: str | os.PathLike[str] | None = None) -> tuple[pd.DataFrame, dict]:
    """One displacement sample per (play, ball seen before and after it) from a recording's tracks.

    Parameters
    ----------
    tracks : DataFrame
        Tracks table from :func:`chladni_models.tracking.track_recording`.
    recording_dir : path-like
        The recording folder (its plays: ``plays.csv`` or the pair file names).
    tracks_source : path-like, optional
        The file ``tracks`` was read from, named in the messages about them.

    Returns
    -------
    samples : DataFrame
        ``note, frequency_hz, x_mm, y_mm, dx_mm, dy_mm, recording, play, particle`` (mm; ``x_mm, y_mm``
        before the play, ``dx_mm, dy_mm`` after minus before).
    metadata : dict
        ``{"table": "samples", "plate": {...}, "notes": [...], "counts": {...}, ...}`` (no provenance; the
        caller adds it).

    Raises
    ------
    InputError
        For an unreadable recording or tracks that lack columns or hold NaN.
    """
    recording = open_recording(recording_dir, require_corners=False)
    return samples_from_recording(tracks, recording, tracks_source=tracks_source)


def displacement_errors(samples: pd.DataFrame, true_samples: pd.DataFrame, match_radius_mm: float = 0.05) -> np.ndarray:
    """Length of the displacement error of each measured sample against the truth, mm.

    Each measured sample is matched, within its play, to the true sample nearest to its start position; a
    sample with no true sample within ``match_radius_mm`` gets ``inf`` (it counts as wrong).

    Parameters
    ----------
    samples, true_samples : DataFrame
        Samples tables (columns ``play``, ``x_mm``, ``y_mm``, ``dx_mm``, ``dy_mm``), e.g. from
        :func:`extract_samples` on the tracks and on ``truth_tracks.parquet`` of a synthetic recording.
    match_radius_mm : float
        Largest start-position distance at which two samples are the same ball's.

    Returns
    -------
    array (n_samples,)
        ``|measured - true displacement|`` in mm, in the order of ``samples.groupby("play")``.
    """
    from scipy.spatial import cKDTree

    errors = [np.empty(0)]
    for play, g in samples.groupby("play"):
        t = true_samples[true_samples["play"] == play]
        if t.empty:
            errors.append(np.full(len(g), np.inf))
            continue
        d, i = cKDTree(t[["x_mm", "y_mm"]].to_numpy()).query(g[["x_mm", "y_mm"]].to_numpy())
        e = g[["dx_mm", "dy_mm"]].to_numpy() - t[["dx_mm", "dy_mm"]].to_numpy()[i]
        errors.append(np.where(d < match_radius_mm, np.hypot(e[:, 0], e[:, 1]), np.inf))
    return np.concatenate(errors)
