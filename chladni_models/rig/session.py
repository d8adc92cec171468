"""A rig session written as a recording, play by play, so that a crash keeps everything up to the last play.

Every session of the rig (``chladni rig check``, ``chladni control``, training on the rig) is a recording folder
in the lab's before/after layout of ``docs/recording-format.md``: for each play ``i`` the frame the controller
decided on (``{id}_{i:06d}_{freq}_{duration}_{amp}_in.jpg``) and the frame after the play and the settle time
(``..._out.jpg``), plus ``recording.json`` (the rig's geometry, particles and note table) and ``plays.csv``. So
``chladni fit-video SESSION`` refits the plate model from the session's own footage: its tracker links the balls
of each pair by a predictive assignment, as they move up to a few mm in a play. (The video layout would need the
frames during the play, which the loop does not take.)

Besides the recording, ``tracker.csv`` has what the live tracker reported: one row per play and controlled particle
(``play, episode, phase, particle, note, name, x_before_mm, y_before_mm, x_mm, y_mm, seen, lost, latency_ms``).

How it stays whole: ``recording.json`` is written first; each play's two images are written to temporary names
and renamed into place, the ``in`` image (a hard link to the previous play's ``out`` image when it is that frame)
before the ``out`` image, then its rows are appended to ``plays.csv`` and ``tracker.csv`` and flushed. A crash
leaves every finished play readable; at worst the play being written has its ``in`` image only, which
:func:`repair_session` (run by :func:`open_session` on an existing folder, and by ``SessionWriter.close``) removes.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import secrets
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models._version import code_line
from chladni_models.core.errors import InputError
from chladni_models.core.fileio import check_output_folder
from chladni_models.recordings.folder import PAIR_PATTERN, RECORDING_FORMAT_VERSION, pair_filename

__all__ = ["PLAYS_FILE", "TRACKER_COLUMNS", "TRACKER_FILE", "SessionWriter", "check_session_folder", "repair_session"]

logger = logging.getLogger(__name__)

#: The play log of a session (the columns of ``plays.csv`` in ``docs/recording-format.md``).
PLAYS_FILE = "plays.csv"
#: What the live tracker reported, one row per play and controlled particle.
TRACKER_FILE = "tracker.csv"
#: Columns of ``tracker.csv``.
TRACKER_COLUMNS = ("play", "episode", "phase", "particle", "note", "name", "x_before_mm", "y_before_mm", "x_mm",
                   "y_mm", "seen", "lost", "latency_ms")
#: Image format of the session's frames: JPEG as the lab's pairs (much smaller than PNG, ``docs/rig.md``; quality
#: below).
SESSION_IMAGE_SUFFIX = ".jpg"
_JPEG_QUALITY = 95
_PLAYS_COLUMNS = ("play", "note", "frequency_hz", "amplitude", "duration_ms", "start_frame", "end_frame")


def repair_session(folder: str | os.PathLike[str]) -> int:
    """Remove what an interrupted write left in a session folder: temporary files and an ``in`` image without
    its ``out`` image. Returns the number of files removed."""
    folder = Path(folder)
    removed = 0
    sides: dict[int, dict[str, Path]] = {}
    for path in folder.iterdir():
        if path.name.startswith(".") and path.name.endswith(".tmp"):
            path.unlink()
            removed += 1
            continue
        m = PAIR_PATTERN.match(path.name)
        if m:
            sides.setdefault(int(m["i"]), {})[m["side"].lower()] = path
    for entry in sides.values():
        if len(entry) == 1:
            next(iter(entry.values())).unlink()
            removed += 1
    if removed:
        logger.warning("%s: removed %d file(s) of an interrupted play", folder, removed)
    return removed


def check_session_folder(path: str | os.PathLike[str]) -> Path:
    """Check, before any work, that a new session can be recorded into ``path``; returns it as a Path.

    A session is written play by play (a crash keeps every play), so it is never built aside and swapped in: an
    existing folder would be written into, hence it is refused outright (there is no ``--force``).

    Raises
    ------
    InputError
        ``path`` exists, is a file, or its parent is not a writable folder.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "exists; a session is recorded into a new folder (give another --session)")
    return check_output_folder(path)


class SessionWriter:
    """Write a rig session into a new recording folder, one play at a time.

    Parameters
    ----------
    folder : path-like
        The session folder; must not exist yet (its parent is created).
    corners_px : array (4, 2)
        The plate's corners in the frames, px.
    plate_size_mm : (float, float)
    particle_diameter_mm : float
    particle_polarity : str
    fps : float
        The camera's frame rate.
    notes : DataFrame
        The note table played (``name, frequency_hz, amplitude, duration_ms``).
    info : mapping, optional
        More keys for ``recording.json`` (free notes: ``camera``, ``rig``, ``description``).

    Raises
    ------
    InputError
        ``folder`` exists, or cannot be written.
    """

    def __init__(self, folder: str | os.PathLike[str], *, corners_px: np.ndarray, plate_size_mm: tuple[float, float],
                 particle_diameter_mm: float, particle_polarity: str, fps: float, notes: pd.DataFrame,
                 info: Mapping[str, Any] | None = None) -> None:
        self.folder = Path(folder)
        if self.folder.exists():
            raise InputError(self.folder, "exists; every rig session is written into a new folder")
        self.notes = notes.reset_index(drop=True)
        self.name = "session"
        self.plays = 0
        self._last_out: tuple[int, Path] | None = None  # (frame id, file) of the last play's out image
        try:
            self.folder.mkdir(parents=True)
            doc = {"format_version": RECORDING_FORMAT_VERSION, "name": self.folder.name, "fps": float(fps),
                   "plate_size_mm": [float(v) for v in plate_size_mm],
                   "corners_px": np.asarray(corners_px, float).reshape(4, 2).tolist(),
                   "particle_diameter_mm": float(particle_diameter_mm), "particle_polarity": particle_polarity,
                   "notes": [{"name": str(r["name"]), "frequency_hz": float(r["frequency_hz"]),
                              "amplitude": float(r["amplitude"]), "duration_ms": float(r["duration_ms"])}
                             for _, r in self.notes.iterrows()],
                   "camera": "rig session", "producer": f"chladni_models {code_line()} rig session",
                   **dict(info or {})}
            self._doc = doc
            self._write_atomic(self.folder / "recording.json", (json.dumps(doc, indent=2) + "\n").encode())
            self._plays_file = open(self.folder / PLAYS_FILE, "w", newline="")
            self._tracker_file = open(self.folder / TRACKER_FILE, "w", newline="")
        except OSError as exc:
            # The folder was made here and holds no play: no debris of a failed start.
            for handle in (getattr(self, "_plays_file", None), getattr(self, "_tracker_file", None)):
                if handle is not None:
                    with contextlib.suppress(OSError):
                        handle.close()
            shutil.rmtree(self.folder, ignore_errors=True)
            raise InputError(self.folder, f"cannot write the session ({exc.strerror or exc})") from None
        self._plays = csv.writer(self._plays_file)
        self._plays.writerow(_PLAYS_COLUMNS)
        self._tracker = csv.writer(self._tracker_file)
        self._tracker.writerow(TRACKER_COLUMNS)
        self._flush()
        self.closed = False
        logger.info("rig session recorded in %s", self.folder)

    def note(self, **keys: Any) -> None:
        """Add ``keys`` to the session's ``recording.json`` (what it was made of: the plate model's and the policy's
        sha256, say), rewritten atomically."""
        self._doc.update(keys)
        try:
            self._write_atomic(self.folder / "recording.json", (json.dumps(self._doc, indent=2) + "\n").encode())
        except OSError as exc:
            raise InputError(self.folder / "recording.json", f"cannot write ({exc.strerror or exc})") from None

    def _write_atomic(self, path: Path, data: bytes) -> None:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            tmp.write_bytes(data)
            os.replace(tmp, path)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def _flush(self) -> None:
        for handle in (self._plays_file, self._tracker_file):
            handle.flush()
            os.fsync(handle.fileno())

    def _encode(self, frame: np.ndarray) -> bytes:
        import cv2

        ok, data = cv2.imencode(SESSION_IMAGE_SUFFIX, frame, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
        if not ok:
            raise InputError(self.folder, "cannot encode a frame")
        return data.tobytes()

    def add_play(self, *, note: int, before: tuple[int, np.ndarray], after: tuple[int, np.ndarray],
                 xy_before_mm: np.ndarray, xy_after_mm: np.ndarray, seen: np.ndarray, lost: np.ndarray,
                 latency_ms: float, episode: int, phase: str) -> None:
        """Write one play: its two frames ``(frame id, image)``, its ``plays.csv`` row and its tracker rows.

        Raises
        ------
        InputError
            When the folder cannot be written (a full disk), naming the file.
        """
        if self.closed:
            raise RuntimeError("the session is closed")
        row = self.notes.iloc[int(note)]
        freq, amp, dur = float(row["frequency_hz"]), float(row["amplitude"]), float(row["duration_ms"])
        i = self.plays
        names = [self.folder / pair_filename(self.name, i, freq, dur, amp, side, SESSION_IMAGE_SUFFIX)
                 for side in ("in", "out")]
        try:
            before_id, before_frame = before
            if self._last_out is not None and self._last_out[0] == before_id:
                # The frame after the last play is the one before this play: one file, two names.
                try:
                    os.link(self._last_out[1], names[0])
                except OSError:
                    self._write_atomic(names[0], self._last_out[1].read_bytes())
            else:
                self._write_atomic(names[0], self._encode(before_frame))
            self._write_atomic(names[1], self._encode(after[1]))
            self._last_out = (after[0], names[1])
            self._plays.writerow([i, str(row["name"]), f"{freq:.6g}", f"{amp:.6g}", f"{dur:.6g}", 2 * i, 2 * i + 1])
            before_xy = np.asarray(xy_before_mm, float).reshape(-1, 2)
            after_xy = np.asarray(xy_after_mm, float).reshape(-1, 2)
            for p in range(len(after_xy)):
                self._tracker.writerow([i, episode, phase, p, int(note), str(row["name"]),
                                        f"{before_xy[p, 0]:.5f}", f"{before_xy[p, 1]:.5f}", f"{after_xy[p, 0]:.5f}",
                                        f"{after_xy[p, 1]:.5f}", int(bool(seen[p])), int(bool(lost[p])),
                                        f"{latency_ms:.4f}"])
            self._flush()
        except OSError as exc:
            raise InputError(exc.filename or self.folder, f"cannot write ({exc.strerror or exc})") from None
        self.plays += 1

    def close(self) -> None:
        """Close the logs (the folder stays: it is the recording; one without any play is removed)."""
        if self.closed:
            return
        self.closed = True
        for handle in (self._plays_file, self._tracker_file):
            with contextlib.suppress(OSError):
                handle.close()
        if self.plays == 0:
            # Nothing was played: no recording to keep (fit-video needs plays), and no debris of a failed start.
            shutil.rmtree(self.folder, ignore_errors=True)
            logger.info("rig session %s: no plays, folder removed", self.folder)
            return
        repair_session(self.folder)
        logger.info("rig session %s: %d plays", self.folder, self.plays)
