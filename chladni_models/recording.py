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
down. Plate coordinates are in mm, origin at the plate's top-left corner as the camera sees it. The
mapping between the two is the homography that sends the four corners to the plate rectangle, so a tilted
camera is handled exactly.

Why this module is long: it is the one reader of the recording format, and the parts of a recording are
validated against each other as it is opened (plays against the frame count, corners against the frame shape,
pair file names against the notes), section by section as ``docs/recording-format.md`` describes them. The
geometry (homography) and the frame access (:class:`FrameSource`) are the seams along which it would split.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import InputError
from .notes import DEFAULT_DURATION_MS, chromatic_notes, resolve_notes
from .tables import PLAYS, normalise_notes

__all__ = [
    "DEFAULT_PARTICLE_DIAMETER_MM",
    "IMAGE_SUFFIXES",
    "PAIR_PATTERN",
    "PLAYS_COLUMNS",
    "RECORDING_FORMAT_VERSION",
    "VIDEO_SUFFIXES",
    "FrameSource",
    "Recording",
    "corner_list",
    "homography",
    "load_json",
    "mm_to_px",
    "notes_from_info",
    "open_recording",
    "pair_filename",
    "plate_size_from_info",
    "px_to_mm",
    "read_plays",
]

logger = logging.getLogger(__name__)

# FFmpeg (inside OpenCV) would print its own complaints about a damaged file on stderr, beside our one-line
# error; silence it unless the user asked for its output.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

#: Version of ``recording.json`` this package writes and reads.
RECORDING_FORMAT_VERSION = 1
#: Video containers read through OpenCV.
VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov")
#: Image files accepted in an image sequence or as pairs.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
#: Columns of ``plays.csv``, in order (an alias of ``chladni_models.tables.PLAYS.columns``, kept for old imports).
PLAYS_COLUMNS = list(PLAYS.columns)
#: The lab's solder balls.
DEFAULT_PARTICLE_DIAMETER_MM = 0.6
#: File names of the lab's before/after pairs: id, play index, frequency (Hz), duration (ms), amplitude, in|out.
PAIR_PATTERN = re.compile(r"^(?P<id>.+)_(?P<i>\d{6})_(?P<freq>\d+(?:\.\d*)?)_(?P<duration>\d+(?:\.\d*)?)_"
                          r"(?P<amp>-?\d+(?:\.\d*)?)_(?P<side>in|out)\.(?:jpe?g|png|tiff?|bmp)$", re.IGNORECASE)
_CORNER_NAMES = ("top_left", "top_right", "bottom_right", "bottom_left")
#: Relative tolerance between a play's frequency and its note's frequency.
FREQUENCY_TOLERANCE = 0.01


def pair_filename(rec_id: str, index: int, frequency_hz: float, duration_ms: float, amplitude: float,
                  side: str, suffix: str = ".jpg") -> str:
    """File name of one image of the lab's before/after pairs (``side`` is ``"in"`` or ``"out"``)."""
    return f"{rec_id}_{index:06d}_{frequency_hz:.0f}_{duration_ms:.0f}_{amplitude:.3f}_{side}{suffix}"


# ---------------------------------------------------------------------------------------------- geometry
def corner_list(value: Any, source: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Parse the plate's four corners in pixels into an array (4, 2) ordered TL, TR, BR, BL.

    Parameters
    ----------
    value : mapping or sequence
        ``{"top_left": [x, y], "top_right": ..., "bottom_right": ..., "bottom_left": ...}``, a list of four
        ``[x, y]`` in that order, or eight numbers.
    source : path-like, optional
        Named in errors.
    """
    try:
        if isinstance(value, Mapping):
            pts = [value[name] for name in _CORNER_NAMES]
        else:
            pts = list(value)
            if len(pts) == 8 and not isinstance(pts[0], Sequence):
                pts = [pts[0:2], pts[2:4], pts[4:6], pts[6:8]]
        arr = np.asarray(pts, dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(source, f"plate corners must be four [x, y] pixel pairs (TL, TR, BR, BL): {exc!r}") from None
    if arr.shape != (4, 2) or not np.all(np.isfinite(arr)):
        raise InputError(source, f"plate corners must be four finite [x, y] pixel pairs, got shape {arr.shape}")
    # Convex, clockwise on screen (y down), non-degenerate.
    cross = []
    for k in range(4):
        a, b, c = arr[k], arr[(k + 1) % 4], arr[(k + 2) % 4]
        cross.append((b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]))
    if not all(v > 0 for v in cross):
        raise InputError(source, "plate corners do not form a convex quadrilateral in the order top-left, "
                                 "top-right, bottom-right, bottom-left")
    return arr


def homography(corners_px: np.ndarray, plate_size_mm: tuple[float, float]) -> np.ndarray:
    """The 3x3 homography that maps pixel coordinates to plate mm.

    Parameters
    ----------
    corners_px : array (4, 2)
        Plate corners TL, TR, BR, BL in pixels.
    plate_size_mm : (float, float)
        Plate width and height, mm.

    Returns
    -------
    array (3, 3)
        ``H`` with ``[x_mm, y_mm, 1] ~ H @ [x_px, y_px, 1]``.
    """
    w, h = plate_size_mm
    dst = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    return _solve_homography(np.asarray(corners_px, float), dst)


def _solve_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    a = []
    b = []
    for (x, y), (u, v) in zip(src, dst, strict=True):
        a.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        b.append(u)
        a.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        b.append(v)
    sol = np.linalg.solve(np.asarray(a, float), np.asarray(b, float))
    return np.append(sol, 1.0).reshape(3, 3)


def _apply(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    x, y = xy[..., 0], xy[..., 1]
    den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return np.stack([(h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den,
                     (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den], axis=-1)


def px_to_mm(h_px_to_mm: np.ndarray, xy_px: np.ndarray) -> np.ndarray:
    """Map pixel positions (..., 2) to plate mm (..., 2) with the homography from :func:`homography`."""
    return _apply(h_px_to_mm, xy_px)


def mm_to_px(h_px_to_mm: np.ndarray, xy_mm: np.ndarray) -> np.ndarray:
    """Map plate positions in mm (..., 2) to pixels (..., 2) (inverse of :func:`px_to_mm`)."""
    return _apply(np.linalg.inv(h_px_to_mm), xy_mm)


# ---------------------------------------------------------------------------------------------- frames
class FrameSource:
    """Random access to the grayscale frames of a recording (video file, image folder or image list).

    Frames are returned as ``uint8`` arrays ``(height, width)``. A frame that cannot be decoded is
    returned as ``None`` (the caller reports and skips it).
    """

    def __init__(self, kind: str, path: Path, files: list[Path] | None = None) -> None:
        self.kind = kind  # "video" or "images"
        self.path = path
        self.files = files or []
        self._n_frames: int | None = None
        self._shape: tuple[int, int] | None = None

    # -- basic properties
    @property
    def n_frames(self) -> int:
        """Number of frames (for a video: as decoded, see :meth:`probe`)."""
        if self._n_frames is None:
            self.probe()
        assert self._n_frames is not None
        return self._n_frames

    @property
    def shape(self) -> tuple[int, int]:
        """Frame shape ``(height, width)`` in pixels."""
        if self._shape is None:
            self.probe()
        assert self._shape is not None
        return self._shape

    def probe(self) -> None:
        """Open the source and read its frame count and shape, raising :class:`InputError` if unreadable."""
        if self.kind == "images":
            if not self.files:
                raise InputError(self.path, "image sequence has no images")
            first = _read_image(self.files[0])
            if first is None:
                raise InputError(self.files[0], "unreadable image")
            self._shape = first.shape
            self._n_frames = len(self.files)
            return
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise InputError(self.path, "unreadable video (OpenCV cannot open it)")
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            ok, frame = cap.read()
            if not ok or frame is None:
                raise InputError(self.path, "unreadable video (no frame can be decoded)")
            self._shape = frame.shape[:2]
        finally:
            cap.release()
        if count <= 0:
            raise InputError(self.path, "unreadable video (no frame count in the container)")
        self._n_frames = count

    def iter_frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray | None]]:
        """Yield ``(frame_index, image or None)`` for frames ``start .. stop - 1``."""
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        if self.kind == "images":
            for k in range(start, stop):
                yield k, _read_image(self.files[k])
            return
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        try:
            if start:
                cap.set(cv2.CAP_PROP_POS_FRAMES, start)
            k = start
            failures = 0
            while k < stop:
                ok, frame = cap.read()
                if not ok or frame is None:
                    # A frame that does not decode: report it and try to go on after it.
                    yield k, None
                    failures += 1
                    k += 1
                    if failures > 50:
                        for j in range(k, stop):
                            yield j, None
                        return
                    cap.set(cv2.CAP_PROP_POS_FRAMES, k)
                    continue
                failures = 0
                if frame.ndim == 3:
                    frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
                if frame.shape != self.shape:
                    yield k, None
                else:
                    yield k, frame
                k += 1
        finally:
            cap.release()


def _read_image(path: Path) -> np.ndarray | None:
    import cv2

    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    return image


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
        The note table (:data:`chladni_models.notes.NOTE_COLUMNS`).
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
        Columns :data:`chladni_models.tables.PLAYS` with ``note`` as a 0-based int, sorted by ``start_frame``.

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
    from .fileio import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(dict(info), indent=2) + "\n")
