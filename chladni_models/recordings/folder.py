"""Recordings: the camera's frames of a plate, its plays and its geometry (see ``docs/recording-format.md``).

A recording is a folder (usually under ``raw_videos/``) in one of two layouts:

``video``
    A video file (``.avi``, ``.mp4``, ``.mkv``, read through OpenCV) or an image-sequence folder, with
    ``plays.csv`` (one row per play: ``play, note, frequency_hz, amplitude, duration_ms, start_frame,
    end_frame``) and ``recording.json`` (fps, plate size, the plate's four corners in pixels, particle
    diameter, camera and material notes).
``pairs``
    The lab's before/after image pairs ``{id}_{i:06d}_{freq:.0f}_{duration:.0f}_{amp:.3f}_in.jpg`` and
    ``..._out.jpg`` (one pair per play). The plate's corners come from a ``recording.json`` beside them or
    are given by the caller. Frame ``2 k`` is the ``in`` image of the ``k``-th pair (sorted by ``i``) and
    frame ``2 k + 1`` its ``out`` image.

Pixel coordinates are ``(x_px, y_px)`` with the origin at the centre of the top-left pixel, x right and y
down. Plate coordinates are in mm, origin at the plate's top-left corner as the camera sees it.

The parts of a recording are validated against each other as it is opened (plays against the frame count,
corners against the frame shape, pair file names against the notes), section by section as
``docs/recording-format.md`` describes them; the geometry is :mod:`.homography`, the frame access :mod:`.frames`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.notes import DEFAULT_DURATION_MS, chromatic_notes, resolve_notes
from chladni_models.core.tables import PLAYS, normalise_notes
from chladni_models.recordings.frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES, FrameSource
from chladni_models.recordings.homography import (
    corner_list,
    homography,
)

__all__ = ["DEFAULT_PARTICLE_DIAMETER_MM", "PAIR_PATTERN", "PLAYS_COLUMNS", "RECORDING_FORMAT_VERSION", "Recording",
           "load_json", "notes_from_info", "open_recording", "pair_filename", "plate_size_from_info",
           "read_plays"]

logger = logging.getLogger(__name__)

#: Version of ``recording.json`` this package writes and reads.
RECORDING_FORMAT_VERSION = 1
#: Columns of ``plays.csv``, in order (an alias of ``chladni_models.core.tables.PLAYS.columns``, kept for old imports).
PLAYS_COLUMNS = list(PLAYS.columns)
#: The lab's solder balls.
DEFAULT_PARTICLE_DIAMETER_MM = 0.6
#: File names of the lab's before/after pairs: id, play index, frequency (Hz), duration (ms), amplitude, in|out.
PAIR_PATTERN = re.compile(r"^(?P<id>.+)_(?P<i>\d{6})_(?P<freq>\d+(?:\.\d*)?)_(?P<duration>\d+(?:\.\d*)?)_"
                          r"(?P<amp>-?\d+(?:\.\d*)?)_(?P<side>in|out)\.(?:jpe?g|png|tiff?|bmp)$", re.IGNORECASE)
#: Relative tolerance between a play's frequency and its note's frequency.
FREQUENCY_TOLERANCE = 0.01


def pair_filename(rec_id: str, index: int, frequency_hz: float, duration_ms: float, amplitude: float,
                  side: str, suffix: str = ".jpg") -> str:
    """File name of one image of the lab's before/after pairs (``side`` is ``"in"`` or ``"out"``)."""
    return f"{rec_id}_{index:06d}_{frequency_hz:.0f}_{duration_ms:.0f}_{amplitude:.3f}_{side}{suffix}"


















# ---------------------------------------------------------------------------------------------- recording
@dataclass
class Recording:
    """An opened, validated recording.

    Attributes
    ----------
    path : Path
        The recording folder.
    name : str
        Its name (the folder name), used as the ``recording`` column of tracks and samples.
    layout : str
        ``"video"`` or ``"pairs"``.
    info : dict
        The ``recording.json`` contents (or what stands for them for pairs without one).
    plays : DataFrame
        One row per play: ``play, note (0-based int), frequency_hz, amplitude, duration_ms, start_frame,
        end_frame``, sorted by ``start_frame``.
    notes : DataFrame
        The note table (:data:`chladni_models.core.notes.NOTE_COLUMNS`).
    frames : FrameSource
        The frames.
    corners_px : array (4, 2)
        Plate corners TL, TR, BR, BL in pixels.
    plate_size_mm : (float, float)
        Plate width and height in mm.
    particle_diameter_mm : float
        Nominal particle diameter, mm.
    fps : float
        Frame rate (NaN for pairs).
    """

    path: Path
    name: str
    layout: str
    info: dict[str, Any]
    plays: pd.DataFrame
    notes: pd.DataFrame
    frames: FrameSource
    corners_px: np.ndarray
    plate_size_mm: tuple[float, float]
    particle_diameter_mm: float
    fps: float
    sources: list[Path] = field(default_factory=list)

    @property
    def h_px_to_mm(self) -> np.ndarray:
        """Homography pixel -> plate mm (3, 3)."""
        return homography(self.corners_px, self.plate_size_mm)

    @property
    def px_per_mm(self) -> float:
        """Mean image scale over the plate, pixels per mm."""
        c = self.corners_px
        w, h = self.plate_size_mm
        top, bottom = np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[2] - c[3])
        left, right = np.linalg.norm(c[3] - c[0]), np.linalg.norm(c[2] - c[1])
        return float((top + bottom) / (2 * w) + (left + right) / (2 * h)) / 2

    def check_geometry(self) -> None:
        """Raise :class:`InputError` when the plate region does not lie inside the frames."""
        height, width = self.frames.shape
        c = self.corners_px
        tol = 2.0
        if c[:, 0].min() < -0.5 - tol or c[:, 1].min() < -0.5 - tol or c[:, 0].max() > width - 0.5 + tol \
                or c[:, 1].max() > height - 0.5 + tol:
            raise InputError(self.info_path, f"plate region (corners {c.round(1).tolist()} px) lies outside the "
                                             f"{width}x{height} image")

    @property
    def info_path(self) -> Path:
        """Path of ``recording.json``."""
        return self.path / "recording.json"

    def metadata(self) -> dict[str, Any]:
        """JSON-able description of the recording, as stored in the tracks table's metadata."""
        info = dict(self.info)
        info.update({
            "name": self.name,
            "layout": self.layout,
            "fps": None if not math.isfinite(self.fps) else self.fps,
            "plate_size_mm": list(self.plate_size_mm),
            "corners_px": self.corners_px.tolist(),
            "particle_diameter_mm": self.particle_diameter_mm,
            "n_frames": self.frames.n_frames,
            "frame_shape_px": list(self.frames.shape),
            "n_plays": len(self.plays),
        })
        return info


def load_json(path: Path) -> dict[str, Any]:
    """A JSON object read from ``path`` (``recording.json``, ``rig.json``); one-line InputError otherwise."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(path, f"unreadable ({exc.strerror or exc})") from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(path, "must hold a JSON object")
    return data


def _number(info: Mapping[str, Any], key: str, path: Path, default: float | None = None,
            positive: bool = True) -> float:
    if key not in info or info[key] is None:
        if default is None:
            raise InputError(path, f"lacks {key!r}")
        return float(default)
    try:
        value = float(info[key])
    except (TypeError, ValueError):
        raise InputError(path, f"{key!r} must be a number, got {info[key]!r}") from None
    if not math.isfinite(value) or (positive and value <= 0):
        raise InputError(path, f"{key!r} must be a positive number, got {info[key]!r}")
    return value


def plate_size_from_info(info: Mapping[str, Any], path: Path,
                         default: tuple[float, float] | None) -> tuple[float, float]:
    """``info["plate_size_mm"]`` (W or [W, H], mm, positive) as ``(W, H)``; ``default`` when absent (None: required).
    """
    value = info.get("plate_size_mm")
    if value is None:
        if default is None:
            raise InputError(path, "lacks 'plate_size_mm'")
        return default
    try:
        parts = [float(value)] * 2 if isinstance(value, int | float) else [float(v) for v in value]
    except (TypeError, ValueError):
        raise InputError(path, f"'plate_size_mm' must be W or [W, H] in mm, got {value!r}") from None
    if len(parts) != 2 or not all(math.isfinite(v) and v > 0 for v in parts):
        raise InputError(path, f"'plate_size_mm' must be W or [W, H] positive mm, got {value!r}")
    return (parts[0], parts[1])


def notes_from_info(info: Mapping[str, Any], path: Path) -> pd.DataFrame:
    """The note table of ``recording.json``: its ``notes`` in order (amplitude unknown and 500 ms plays where an
    entry does not give them), else the chromatic scale."""
    if "notes" not in info or info["notes"] is None:
        return chromatic_notes()
    try:
        notes = pd.DataFrame(info["notes"])
        missing = [c for c in ("name", "frequency_hz") if c not in notes.columns]
        if missing or notes.empty:
            raise ValueError(f"lacks {', '.join(missing) or 'rows'}")
    except (TypeError, ValueError) as exc:
        raise InputError(path, f"'notes' must be a list of {{name, frequency_hz, ...}} objects ({exc})") from None
    notes = notes.assign(note=np.arange(len(notes), dtype=np.int64))
    for col, default in (("amplitude", np.nan), ("duration_ms", DEFAULT_DURATION_MS)):
        notes[col] = notes[col].where(notes[col].notna(), default) if col in notes.columns else default
    return normalise_notes(notes, path)


def read_plays(path: str | os.PathLike[str], notes: pd.DataFrame, n_frames: int | None = None) -> pd.DataFrame:
    """Read and validate ``plays.csv``.

    Parameters
    ----------
    path : path-like
        The CSV file.
    notes : DataFrame
        Note table the ``note`` column is resolved against (names like ``A7`` or 0-based indices).
    n_frames : int, optional
        Frames in the recording; plays must end before it.

    Returns
    -------
    DataFrame
        Columns :data:`chladni_models.core.tables.PLAYS` with ``note`` as a 0-based int, sorted by ``start_frame``.

    Raises
    ------
    InputError
        Missing file or columns, non-numeric or NaN values, unknown notes, a frequency that does not match
        its note, ``end_frame <= start_frame``, frames past the end, overlapping plays, duplicate play ids.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file (every video recording needs plays.csv)")
    try:
        raw = pd.read_csv(path, dtype={"note": str})
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise InputError(path, f"unreadable CSV ({' '.join(str(exc).split())})") from None
    raw.columns = [str(c).strip() for c in raw.columns]
    required = ["play", "note", "start_frame", "end_frame"]
    missing = [c for c in required if c not in raw.columns]
    if missing:
        raise InputError(path, f"lacks column(s) {', '.join(missing)}")
    if raw.empty:
        raise InputError(path, "has no plays")
    if raw["note"].isna().any():
        rows = (np.flatnonzero(raw["note"].isna().to_numpy()) + 2).tolist()[:5]
        raise InputError(path, f"empty note on line(s) {rows}")
    note = resolve_notes(raw["note"].tolist(), notes, source=str(path))
    out = pd.DataFrame({"play": raw["play"], "note": note})
    for col in ("play", "start_frame", "end_frame"):
        values = pd.to_numeric(raw[col], errors="coerce")
        bad = ~np.isfinite(values.to_numpy(float)) | (values.to_numpy(float) != np.round(values.to_numpy(float)))
        if bad.any():
            raise InputError(path, f"column {col!r} needs whole numbers; bad on line(s) "
                                   f"{(np.flatnonzero(bad) + 2).tolist()[:5]}")
        out[col] = values.astype(np.int64)
    note_freq = notes["frequency_hz"].to_numpy(float)[note]
    for col, default in (("frequency_hz", note_freq), ("amplitude", notes["amplitude"].to_numpy(float)[note]),
                         ("duration_ms", notes["duration_ms"].to_numpy(float)[note])):
        if col in raw.columns:
            values = pd.to_numeric(raw[col], errors="coerce").to_numpy(float)
            if col == "frequency_hz" and not np.all(np.isfinite(values)):
                raise InputError(path, f"column 'frequency_hz' has missing or non-numeric values on line(s) "
                                       f"{(np.flatnonzero(~np.isfinite(values)) + 2).tolist()[:5]}")
        else:
            values = np.asarray(default, float)
        out[col] = values
    mismatch = np.abs(out["frequency_hz"].to_numpy() - note_freq) > FREQUENCY_TOLERANCE * note_freq
    if mismatch.any():
        k = int(np.flatnonzero(mismatch)[0])
        raise InputError(path, f"line {k + 2}: frequency_hz {out['frequency_hz'].iloc[k]:g} does not match note "
                               f"{notes['name'].iloc[note[k]]} ({note_freq[k]:.2f} Hz)")
    if out["play"].duplicated().any():
        raise InputError(path, f"duplicate play id(s) {out['play'][out['play'].duplicated()].unique()[:5].tolist()}")
    if (out["start_frame"] < 0).any():
        raise InputError(path, "negative start_frame")
    bad = out["end_frame"] <= out["start_frame"]
    if bad.any():
        raise InputError(path, f"end_frame must be after start_frame (play {out['play'][bad].iloc[0]})")
    if n_frames is not None and (out["end_frame"] >= n_frames).any():
        k = int(np.flatnonzero((out["end_frame"] >= n_frames).to_numpy())[0])
        raise InputError(path, f"play {out['play'].iloc[k]} ends at frame {out['end_frame'].iloc[k]}, past the "
                               f"end of the recording ({n_frames} frames)")
    out = out.sort_values("start_frame", kind="stable").reset_index(drop=True)
    overlap = out["start_frame"].to_numpy()[1:] < out["end_frame"].to_numpy()[:-1]
    if overlap.any():
        k = int(np.flatnonzero(overlap)[0])
        raise InputError(path, f"plays {out['play'].iloc[k]} and {out['play'].iloc[k + 1]} overlap (frames "
                               f"{out['start_frame'].iloc[k]}-{out['end_frame'].iloc[k]} and "
                               f"{out['start_frame'].iloc[k + 1]}-{out['end_frame'].iloc[k + 1]})")
    return out[list(PLAYS.columns)]


def _find_frames(folder: Path, info: Mapping[str, Any], info_path: Path) -> FrameSource:
    name = info.get("frames") or info.get("video")
    if name:
        target = folder / str(name)
        if not target.exists():
            raise InputError(info_path, f"'frames' names {name!r}, which does not exist")
    else:
        videos = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
        if len(videos) > 1:
            raise InputError(folder, f"several videos ({', '.join(p.name for p in videos)}); name one with "
                                     f"'frames' in recording.json")
        if videos:
            target = videos[0]
        elif (folder / "frames").is_dir():
            target = folder / "frames"
        else:
            raise InputError(folder, "no video (.avi, .mp4, .mkv) or frames/ image folder")
    if target.is_dir():
        files = sorted(p for p in target.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(target, "image-sequence folder holds no images")
        return FrameSource("images", target, files)
    if target.suffix.lower() not in VIDEO_SUFFIXES:
        raise InputError(target, f"not a video file (expected {', '.join(VIDEO_SUFFIXES)})")
    if target.stat().st_size == 0:
        raise InputError(target, "unreadable video (empty file)")
    return FrameSource("video", target)


def _pairs(folder: Path) -> list[tuple[int, dict[str, str], Path, Path]]:
    found: dict[int, dict[str, Any]] = {}
    for p in folder.iterdir():
        m = PAIR_PATTERN.match(p.name)
        if not m:
            continue
        entry = found.setdefault(int(m["i"]), {"meta": m.groupdict()})
        if m["side"].lower() in entry:
            raise InputError(p, f"second {m['side']} image for play {int(m['i'])}")
        entry[m["side"].lower()] = p
    out = []
    for i in sorted(found):
        entry = found[i]
        if "in" not in entry or "out" not in entry:
            missing = "out" if "in" in entry else "in"
            have = entry.get("in") or entry.get("out")
            raise InputError(have, f"play {i} has no matching _{missing} image")
        out.append((i, entry["meta"], entry["in"], entry["out"]))
    return out


def open_recording(path: str | os.PathLike[str], *, corners_px: Any = None,
                   plate_size_mm: tuple[float, float] | None = None, require_corners: bool = True) -> Recording:
    """Open and validate a recording folder in either layout.

    Parameters
    ----------
    path : path-like
        The recording folder.
    corners_px : sequence, optional
        Plate corners TL, TR, BR, BL in pixels; overrides ``recording.json`` (needed for image pairs
        without one).
    plate_size_mm : (float, float), optional
        Plate size; overrides ``recording.json`` (default for pairs without one: 50 x 50 mm).
    require_corners : bool
        When False, image pairs without corners are accepted and the whole image stands for the plate
        (enough to read their plays, not to track them).

    Raises
    ------
    InputError
        For anything missing, unreadable or inconsistent (see ``docs/recording-format.md``).
    """
    folder = Path(path)
    if not folder.exists():
        raise InputError(folder, "no such recording folder")
    if not folder.is_dir():
        raise InputError(folder, "a recording is a folder (with a video or image pairs, plays.csv and "
                                 "recording.json)")
    info_path = folder / "recording.json"
    info = load_json(info_path) if info_path.exists() else None
    pairs = _pairs(folder)
    sources: list[Path] = []
    if pairs:
        layout = "pairs"
        info = dict(info or {})
        plate = plate_size_mm or plate_size_from_info(info, info_path, (50.0, 50.0))
        corners_value = corners_px if corners_px is not None else info.get("corners_px")
        if corners_value is None and not require_corners:
            h0, w0 = FrameSource("images", folder, [pairs[0][2]]).shape
            corners_value = [[0, 0], [w0 - 1, 0], [w0 - 1, h0 - 1], [0, h0 - 1]]
        if corners_value is None:
            raise InputError(folder, "image pairs need the plate's corners: give --corners-px or a "
                                     "recording.json with 'corners_px'")
        corners = corner_list(corners_value, None if corners_px is not None else info_path)
        notes = notes_from_info(info, info_path)
        diameter = _number(info, "particle_diameter_mm", info_path, DEFAULT_PARTICLE_DIAMETER_MM)
        rows = []
        files: list[Path] = []
        freqs = notes["frequency_hz"].to_numpy(float)
        for k, (i, meta, pin, pout) in enumerate(pairs):
            f = float(meta["freq"])
            j = int(np.argmin(np.abs(freqs - f)))
            # The file name rounds the frequency to whole Hz.
            if abs(freqs[j] - f) > max(FREQUENCY_TOLERANCE * freqs[j], 0.51):
                raise InputError(pin, f"frequency {f:g} Hz is not one of the recording's notes (nearest "
                                      f"{notes['name'].iloc[j]}, {freqs[j]:.2f} Hz)")
            rows.append({"play": i, "note": j, "frequency_hz": float(freqs[j]), "amplitude": float(meta["amp"]),
                         "duration_ms": float(meta["duration"]), "start_frame": 2 * k, "end_frame": 2 * k + 1})
            files += [pin, pout]
        plays = pd.DataFrame(rows, columns=list(PLAYS.columns))
        frames = FrameSource("images", folder, files)
        fps = float("nan")
        name = str(info.get("name") or folder.name)
        if info_path.exists():
            sources.append(info_path)
    else:
        layout = "video"
        if info is None:
            raise InputError(info_path, "no such file (a video recording needs recording.json; image pairs "
                                        "named {id}_{i:06d}_{freq}_{duration}_{amp}_in.jpg/_out.jpg were not found)")
        version = info.get("format_version", RECORDING_FORMAT_VERSION)
        if version != RECORDING_FORMAT_VERSION:
            raise InputError(info_path, f"unknown format_version {version!r} (this package reads "
                                        f"{RECORDING_FORMAT_VERSION})")
        fps = _number(info, "fps", info_path)
        plate = plate_size_mm or plate_size_from_info(info, info_path, None)
        if corners_px is None and "corners_px" not in info:
            raise InputError(info_path, "lacks 'corners_px' (the plate's four corners in pixels)")
        corners = corner_list(corners_px if corners_px is not None else info["corners_px"], info_path)
        diameter = _number(info, "particle_diameter_mm", info_path, DEFAULT_PARTICLE_DIAMETER_MM)
        notes = notes_from_info(info, info_path)
        frames = _find_frames(folder, info, info_path)
        frames.probe()
        plays = read_plays(folder / "plays.csv", notes, frames.n_frames)
        name = str(info.get("name") or folder.name)
        sources += [info_path, folder / "plays.csv"]
    polarity = str(info.get("particle_polarity", "bright"))
    if polarity not in ("bright", "dark"):
        raise InputError(info_path, f"'particle_polarity' must be 'bright' or 'dark', got {polarity!r}")
    rec = Recording(path=folder, name=name, layout=layout, info=dict(info), plays=plays, notes=notes,
                    frames=frames, corners_px=corners, plate_size_mm=plate, particle_diameter_mm=diameter,
                    fps=fps, sources=sources)
    rec.frames.probe()
    rec.check_geometry()
    if rec.particle_diameter_mm * rec.px_per_mm < 2.0:
        raise InputError(info_path, f"particles are {rec.particle_diameter_mm * rec.px_per_mm:.1f} px across; "
                                    f"at least 2 px are needed to locate them")
    logger.info("recording %s: %s layout, %d frames %dx%d, %d plays, %.2f px/mm", folder, layout,
                rec.frames.n_frames, rec.frames.shape[1], rec.frames.shape[0], len(plays), rec.px_per_mm)
    return rec


def write_recording_json(path: str | os.PathLike[str], info: Mapping[str, Any]) -> None:
    """Write ``recording.json`` atomically."""
    from chladni_models.core.fileio import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(dict(info), indent=2) + "\n")
