"""Camera backends: where the rig's frames come from, behind one small interface (:class:`Camera`).

``opencv``
    :class:`OpenCVCamera`, OpenCV's ``VideoCapture``: a USB/UVC camera by index, a video file, or a network
    stream (``rtsp://``, ``http://``). OpenCV is a dependency of the package, imported when the camera is opened.
``replay``
    :class:`ReplayCamera`, the frames of a recording folder played back in order as if live: a dry run of the
    whole loop on a recorded session (the frames do not respond to the notes played).
``virtual``
    :class:`chladni_models.rig.virtual.VirtualCamera`, the synthetic camera drawing the virtual plate.

A GenICam camera (industrial GigE Vision / USB3 Vision cameras, e.g. through the ``harvesters`` package) is one
more class with the same four members: ``open`` the device in ``__init__``, return ``(frame, t_s)`` from
:meth:`Camera.grab` (an 8-bit grayscale array and the time it was taken, ``time.perf_counter`` seconds), and
release it in ``close``; then one line in :func:`open_camera` and a backend name in
:data:`chladni_models.rig.config.CAMERA_BACKENDS`. It is not written yet: there is no such camera here to test it.

Frames are ``uint8`` arrays ``(height, width)``; colour frames are converted to gray.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from chladni_models.core.errors import InputError

if TYPE_CHECKING:
    from chladni_models.rig.config import CameraConfig

__all__ = ["Camera", "OpenCVCamera", "ReplayCamera", "open_camera"]

logger = logging.getLogger(__name__)

#: Frames a camera may fail to deliver in a row before it counts as gone.
_MAX_READ_FAILURES = 5


@runtime_checkable
class Camera(Protocol):
    """What the rig needs of a camera.

    Attributes
    ----------
    fps : float
        Frame rate, frames/s.
    """

    fps: float

    def grab(self) -> tuple[np.ndarray, float]:
        """The newest frame, ``uint8 (height, width)``, and when it was taken (``time.perf_counter()`` s).

        Raises
        ------
        InputError
            When the camera delivers no frame (unplugged, end of a file or recording).
        """
        ...

    def close(self) -> None:
        """Release the device."""
        ...


class _CameraBase:
    """Context-manager support shared by the backends."""

    def close(self) -> None:  # pragma: no cover - overridden
        pass

    def __enter__(self) -> _CameraBase:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self.close()


def _gray(frame: np.ndarray) -> np.ndarray:
    """An 8-bit grayscale view of a frame (BGR or BGRA converted; 16-bit scaled down)."""
    import cv2

    if frame.ndim == 3:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if frame.dtype != np.uint8:
        frame = (frame.astype(np.float32) * (255.0 / max(1.0, float(np.iinfo(frame.dtype).max)))
                 if frame.dtype.kind in "ui" else np.clip(frame, 0, 255)).astype(np.uint8)
    return frame


def _quietly(cv2: Any, call: Any) -> Any:
    """``call()`` with OpenCV's own warnings off: a camera that cannot be opened is our one-line error, not
    OpenCV's lines on stderr beside it."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    if log is None:
        return call()
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        return call()
    finally:
        log.setLogLevel(level)


class OpenCVCamera(_CameraBase):
    """A camera, video file or stream through OpenCV's ``VideoCapture``.

    Parameters
    ----------
    device : int or str
        Camera index (0, 1, ...), a video file, or a stream URL.
    fps : float
        Frame rate asked of the camera (``CAP_PROP_FPS``; a file or a stream keeps its own).
    exposure_ms : float, optional
        Exposure time asked of the camera (``CAP_PROP_EXPOSURE``, which most UVC drivers take in ms after manual
        exposure is selected with ``CAP_PROP_AUTO_EXPOSURE``); None leaves the camera's automatic exposure.
    source : path-like, optional
        Named in errors (``rig.json``).

    Notes
    -----
    A camera buffers frames; a live camera is asked for a buffer of one (``CAP_PROP_BUFFERSIZE``, where the
    driver allows it) and :meth:`grab` drops the buffered frame before reading, so the frame it returns was taken
    after the call (at most one frame interval later), not before the last play.

    Raises
    ------
    InputError
        When OpenCV cannot open the device.
    """

    def __init__(self, device: int | str, fps: float, exposure_ms: float | None = None, *,
                 source: str | os.PathLike[str] | None = None) -> None:
        import cv2

        self.cv2 = cv2
        self.device = device
        self.source = source
        self.capture = _quietly(cv2, lambda: cv2.VideoCapture(device))
        if not self.capture.isOpened():
            self.capture.release()
            raise InputError(source, f"camera {device!r}: OpenCV cannot open it (no such camera, file or stream)")
        if isinstance(device, int):
            # Only a live camera takes these; a file or a stream has its own rate.
            self.capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
            self.capture.set(cv2.CAP_PROP_FPS, float(fps))
            if exposure_ms is not None:
                self.capture.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # 1: manual in V4L2's menu
                self.capture.set(cv2.CAP_PROP_EXPOSURE, float(exposure_ms))
        reported = float(self.capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = reported if reported > 0 else float(fps)
        logger.info("opencv camera %r opened at %.1f frames/s", device, self.fps)

    def grab(self) -> tuple[np.ndarray, float]:
        """The newest frame (gray) and its time; see :class:`Camera`."""
        if isinstance(self.device, int):
            self.capture.grab()  # the buffered frame may predate the play
        for _ in range(_MAX_READ_FAILURES):
            ok, frame = self.capture.read()
            taken = time.perf_counter()
            if ok and frame is not None:
                return _gray(np.asarray(frame)), taken
        raise InputError(self.source, f"camera {self.device!r} delivers no frame (unplugged, or the end of the "
                                      f"file or stream)")

    def close(self) -> None:
        """Release the capture."""
        self.capture.release()


class ReplayCamera(_CameraBase):
    """The frames of a recording folder, one per :meth:`grab`, in order, as if live.

    Parameters
    ----------
    recording : path-like
        A recording folder (any layout of ``docs/recording-format.md``).
    fps : float, optional
        Frame rate reported (default: the recording's; 42 for image pairs, which have none).
    realtime : bool
        Wait one frame interval between grabs, as a live camera would.

    Attributes
    ----------
    corners_px : array (4, 2)
        The recording's plate corners (a replayed session needs no corners of its own).
    frame_index : int
        Index of the next frame.

    Raises
    ------
    InputError
        For a recording that cannot be opened; from :meth:`grab`, at its end.
    """

    def __init__(self, recording: str | os.PathLike[str], fps: float | None = None, *, realtime: bool = False) -> None:
        from chladni_models.recordings.folder import open_recording

        self.recording = open_recording(recording, require_corners=False)
        self.corners_px = self.recording.corners_px
        rate = fps if fps is not None else self.recording.fps
        self.fps = float(rate) if rate is not None and np.isfinite(rate) else 42.0
        self.realtime = realtime
        self.frame_index = 0
        self._frames = self.recording.frames.iter_frames(0)
        self._last = 0.0

    def grab(self) -> tuple[np.ndarray, float]:
        """The next frame of the recording and its time (damaged frames are skipped)."""
        while True:
            try:
                k, frame = next(self._frames)
            except StopIteration:
                raise InputError(self.recording.path, f"end of the recording after {self.frame_index} frames") \
                    from None
            self.frame_index = k + 1
            if frame is not None:
                break
        if self.realtime:
            wait = self._last + 1.0 / self.fps - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        self._last = time.perf_counter()
        return frame, self._last

    def close(self) -> None:
        """Stop reading (a video file is released)."""
        self._frames.close()


def open_camera(config: CameraConfig, *, source: str | os.PathLike[str] | None = None, **virtual: Any) -> Camera:
    """Open the camera backend named by ``config.backend``.

    Parameters
    ----------
    config : CameraConfig
        The ``camera`` section of ``rig.json``.
    source : path-like, optional
        Named in errors (``rig.json``).
    **virtual
        For ``virtual``: the keyword arguments of :class:`chladni_models.rig.virtual.VirtualCamera` (the plate
        and the camera geometry), which the virtual rig builds.

    Raises
    ------
    InputError
        A device that cannot be opened.
    """
    if config.backend == "opencv":
        assert config.device is not None and config.fps is not None
        return OpenCVCamera(config.device, config.fps, config.exposure_ms, source=source)
    if config.backend == "replay":
        assert config.recording is not None
        return ReplayCamera(Path(config.recording), config.fps)
    if config.backend == "virtual":
        from chladni_models.rig.virtual import VirtualCamera

        return VirtualCamera(**virtual)
    raise ValueError(f"unknown camera backend {config.backend!r}")
