"""Frame access: a recording's frames from a video file (through OpenCV), an image-sequence folder or the lab's
before/after image pairs, behind one :class:`FrameSource`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from chladni_models.core.errors import InputError

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "FrameSource"]

logger = logging.getLogger(__name__)

# FFmpeg (inside OpenCV) would print its own complaints about a damaged file on stderr, beside our one-line
# error; silence it unless the user asked for its output.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


#: Video containers read through OpenCV.
VIDEO_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov")
#: Image files accepted in an image sequence or as pairs.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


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
