"""The rig's configuration, ``rig.json``: camera, plate geometry, particles, signal output, notes and safety limits.

:func:`read_rig_config` reads and validates every key (see ``docs/rig.md``); each problem is one line
``rig.json: key 'signal.sample_rate_hz' must be a positive number, got 'x'``, and an unknown key is refused with the
nearest known one as a suggestion (a typo would otherwise silently fall back to a default, e.g. the safety limits).

The plate and particle keys (``plate_size_mm``, ``corners_px``, ``particle_diameter_mm``, ``particle_polarity``)
and the note table ``notes`` mean what they mean in ``recording.json`` and are read by the same code: the note
table and the plate size through ``chladni_models.recordings.folder``'s own (private) readers, the corners through its
public :func:`~chladni_models.recordings.homography.corner_list`.
"""

from __future__ import annotations

import difflib
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.task import EVAL_MAX_PLAYS
from chladni_models.recordings.folder import (
    DEFAULT_PARTICLE_DIAMETER_MM,
    load_json,
    notes_from_info,
    plate_size_from_info,
)
from chladni_models.recordings.homography import corner_list
from chladni_models.rig.signal import MIN_SAMPLES_PER_CYCLE, SIGNAL_BACKENDS

__all__ = [
    "CAMERA_BACKENDS",
    "DEFAULT_FRAME_PX",
    "DEFAULT_MAX_LOST_FRAMES",
    "DEFAULT_RAMP_MS",
    "DEFAULT_SETTLE_MS",
    "RIG_FORMAT_VERSION",
    "VIRTUAL_LOOKS",
    "CameraConfig",
    "RigConfig",
    "SafetyConfig",
    "SignalConfig",
    "read_rig_config",
]

logger = logging.getLogger(__name__)

#: Version of ``rig.json`` this package reads.
RIG_FORMAT_VERSION = 1
#: Camera backends by name (``camera.backend``): a real camera through OpenCV, a recording played back as if live,
#: or the simulated plate.
CAMERA_BACKENDS = ("opencv", "replay", "virtual")
#: The virtual camera's frame side, px: at least this (balls a few px across), at most this (a frame is held in
#: memory several times over while it is drawn: 8192 px is 67 MB a copy).
MIN_FRAME_PX, MAX_FRAME_PX = 64, 8192
#: Side of the virtual camera's square frames unless ``camera.frame_px`` says otherwise, px.
DEFAULT_FRAME_PX = 1024
#: How the virtual camera draws (``camera.look``): the lab's camera (light, texture, noise, blur) or plain balls.
VIRTUAL_LOOKS = ("realistic", "clean")
#: Length of each ramp of a tone, ms: long enough against clicks, short beside a 500 ms play.
DEFAULT_RAMP_MS = 10.0
#: Wait after a play before the frame that measures it, ms (the balls roll on briefly after the tone stops).
DEFAULT_SETTLE_MS = 200.0
#: Frames a particle may go unseen before the episode stops.
DEFAULT_MAX_LOST_FRAMES = 10
#: Largest amplitude each backend can output: full scale of an audio interface; +-10 V of an NI analog output.
_BACKEND_MAX_AMPLITUDE = {"sounddevice": 1.0, "nidaqmx": 10.0}

_TOP_KEYS = ("format_version", "description", "camera", "plate_size_mm", "corners_px", "particle_diameter_mm",
             "particle_polarity", "signal", "settle_ms", "notes", "safety")
_CAMERA_KEYS = {"opencv": ("backend", "device", "fps", "exposure_ms"),
                "replay": ("backend", "recording", "fps"),
                "virtual": ("backend", "plate_model", "reference_plate", "fps", "frame_px", "look", "seed",
                            "realtime")}
_SIGNAL_KEYS = ("backend", "device", "channel", "sample_rate_hz", "amplitude", "duration_ms", "ramp_ms")
_SAFETY_KEYS = ("max_amplitude", "max_plays_per_episode", "stop_on_particle_off_plate", "max_lost_frames")


@dataclass(frozen=True)
class CameraConfig:
    """The ``camera`` section.

    Attributes
    ----------
    backend : str
        One of :data:`CAMERA_BACKENDS`.
    device : int or str or None
        OpenCV's camera index or a stream URL / file (``opencv``); None otherwise.
    fps : float or None
        Frame rate, frames/s (``replay``: None takes the recording's).
    exposure_ms : float or None
        Exposure time, ms, where the camera lets it be set; None leaves the camera's own.
    plate_model : Path or None
        The plate model the ``virtual`` plate follows (resolved against the folder of ``rig.json``).
    reference_plate : int or None
        ``virtual``: instead of ``plate_model``, the reference plate of this seed
        (:func:`chladni_models.plates.reference.reference_plate`, built in memory).
    recording : Path or None
        ``replay``: the recording folder played back (resolved against the folder of ``rig.json``).
    frame_px : int
        ``virtual``: side of the square frames, px.
    look : str
        ``virtual``: one of :data:`VIRTUAL_LOOKS`.
    seed : int
        ``virtual``: seed of the virtual plate's noise and of the camera's.
    realtime : bool
        ``virtual``: take as long as the real rig would (plays, settle time, frame interval); else as fast as
        possible.
    """

    backend: str
    device: int | str | None
    fps: float | None
    exposure_ms: float | None = None
    plate_model: Path | None = None
    reference_plate: int | None = None
    recording: Path | None = None
    frame_px: int = DEFAULT_FRAME_PX
    look: str = "realistic"
    seed: int = 0
    realtime: bool = False


@dataclass(frozen=True)
class SignalConfig:
    """The ``signal`` section (the resolved per-note amplitudes and durations are in ``RigConfig.notes``).

    Attributes
    ----------
    backend : str
        One of ``"null"``, ``"sounddevice"``, ``"nidaqmx"``.
    device : int or str or None
        sounddevice's output device (index or name; None: the default output); unused by the others.
    channel : int or str or None
        sounddevice: the 1-based output channel (default 1); nidaqmx: the physical channel (``"Dev1/ao0"``).
    sample_rate_hz : float
        Output sample rate, Hz.
    ramp_ms : float
        Length of each raised-cosine ramp, ms.
    amplitude : float or tuple of float or None
        ``signal.amplitude`` as given: one for all notes, one per note, or None (the note table's).
    duration_ms : float or None
        ``signal.duration_ms`` as given: one for all notes, or None (the note table's, 500 ms by default).
    """

    backend: str
    device: int | str | None
    channel: int | str | None
    sample_rate_hz: float
    ramp_ms: float = DEFAULT_RAMP_MS
    amplitude: float | tuple[float, ...] | None = None
    duration_ms: float | None = None


@dataclass(frozen=True)
class SafetyConfig:
    """The ``safety`` section.

    Attributes
    ----------
    max_amplitude : float
        No note may be played louder (the backend's unit: full scale or V).
    max_plays_per_episode : int
        An episode stops after this many plays.
    stop_on_particle_off_plate : bool
        Stop when the particle leaves the plate.
    max_lost_frames : int
        Stop when the particle is not found in this many frames in a row.
    """

    max_amplitude: float
    max_plays_per_episode: int = EVAL_MAX_PLAYS
    stop_on_particle_off_plate: bool = True
    max_lost_frames: int = DEFAULT_MAX_LOST_FRAMES


@dataclass(frozen=True)
class RigConfig:
    """A validated ``rig.json``.

    Attributes
    ----------
    path : Path
        The file read.
    camera : CameraConfig
    plate_size_mm : (float, float)
        Plate width and height, mm.
    corners_px : array (4, 2) or None
        The plate's corners TL, TR, BR, BL in pixels (None when not given: the virtual camera's own, or the
        replayed recording's).
    particle_diameter_mm : float
    particle_polarity : str
        ``"bright"`` or ``"dark"``.
    signal : SignalConfig
    settle_ms : float
        Wait after each play, ms.
    notes : DataFrame
        The note table (``chladni_models.core.notes.NOTE_COLUMNS``) with the amplitude and duration each note is played
        with.
    safety : SafetyConfig
    description : str
        Free text.
    """

    path: Path
    camera: CameraConfig
    plate_size_mm: tuple[float, float]
    corners_px: np.ndarray | None = field(compare=False)
    particle_diameter_mm: float
    particle_polarity: str
    signal: SignalConfig
    settle_ms: float
    notes: pd.DataFrame = field(compare=False, repr=False)
    safety: SafetyConfig
    description: str = ""


class _Reader:
    """Typed access to the keys of one file, each error naming the file and the dotted key."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, problem: str) -> InputError:
        return InputError(self.path, f"key '{key}' {problem}")

    def section(self, data: Mapping[str, Any], key: str, allowed: Sequence[str], prefix: str = "") -> dict[str, Any]:
        """``data[key]`` as a mapping whose keys are all in ``allowed`` (an unknown one refused with a suggestion)."""
        value = data.get(key) if key else data
        name = f"{prefix}{key}"
        if not isinstance(value, Mapping):
            raise self.fail(name, f"must be an object, got {value!r}") if key else \
                InputError(self.path, "must hold a JSON object")
        self.known(value, allowed, f"{name}." if key else "")
        return dict(value)

    def known(self, data: Mapping[str, Any], allowed: Sequence[str], prefix: str) -> None:
        for key in data:
            if key not in allowed:
                close = difflib.get_close_matches(str(key), allowed, n=1)
                hint = f" (did you mean '{prefix}{close[0]}'?)" if close else f" (known: {', '.join(allowed)})"
                raise InputError(self.path, f"unknown key '{prefix}{key}'{hint}")

    def number(self, data: Mapping[str, Any], key: str, prefix: str, default: float | None = None, *,
               positive: bool = True, required: bool = False) -> float | None:
        """A finite positive (or else non-negative) number, ``default`` when absent or null."""
        value = data.get(key)
        if value is None:
            if required:
                raise self.fail(f"{prefix}{key}", "is required")
            return default
        return self.check_number(value, f"{prefix}{key}", positive=positive)

    def check_number(self, value: Any, name: str, *, positive: bool = True) -> float:
        """``value`` as a float if it is a finite number, positive (or else non-negative); true/false are not."""
        kind = "positive number" if positive else "non-negative number"
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
                or (positive and value <= 0) or value < 0:
            raise self.fail(name, f"must be a {kind}, got {value!r}")
        return float(value)

    def integer(self, data: Mapping[str, Any], key: str, prefix: str, default: int) -> int:
        """A positive whole number, ``default`` when absent."""
        value = data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not float(value).is_integer() \
                or value < 1:
            raise self.fail(f"{prefix}{key}", f"must be a positive whole number, got {value!r}")
        return int(value)

    def choice(self, data: Mapping[str, Any], key: str, prefix: str, choices: Sequence[str],
               default: str | None = None) -> str:
        value = data.get(key, default)
        if value not in choices:
            raise self.fail(f"{prefix}{key}", f"must be one of {', '.join(choices)}, got {value!r}")
        return str(value)


def read_rig_config(path: str | os.PathLike[str]) -> RigConfig:
    """Read and validate ``rig.json``.

    Parameters
    ----------
    path : path-like
        The file (its folder anchors the relative paths inside it, e.g. ``camera.plate_model``).

    Returns
    -------
    RigConfig

    Raises
    ------
    InputError
        For a missing or invalid file, an unknown key, a value of the wrong type or out of range, an amplitude above
        the safety maximum, a ramp not shorter than half the play, or a sample rate below
        :data:`~chladni_models.rig.signal.MIN_SAMPLES_PER_CYCLE` times the highest note's frequency.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    data = load_json(path)
    r = _Reader(path)
    r.section(data, "", _TOP_KEYS)
    version = data.get("format_version", RIG_FORMAT_VERSION)
    if version != RIG_FORMAT_VERSION:
        raise r.fail("format_version", f"must be {RIG_FORMAT_VERSION} (the version this package reads), "
                                       f"got {version!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise r.fail("description", f"must be a string, got {description!r}")

    camera = _camera(r, data)
    plate = plate_size_from_info(data, path, None)
    corners = None
    if data.get("corners_px") is not None:
        try:
            corners = corner_list(data["corners_px"], None)
        except InputError as exc:
            raise r.fail("corners_px", f"is wrong: {exc.problem}") from None
    elif camera.backend == "opencv":
        raise r.fail("corners_px", "is required (the plate's four corners in pixels) for a real camera")
    diameter = r.number(data, "particle_diameter_mm", "", DEFAULT_PARTICLE_DIAMETER_MM)
    polarity = r.choice(data, "particle_polarity", "", ("bright", "dark"), "bright")
    settle_ms = r.number(data, "settle_ms", "", DEFAULT_SETTLE_MS)

    safety_data = r.section(data, "safety", _SAFETY_KEYS)
    stop_off = safety_data.get("stop_on_particle_off_plate", True)
    if not isinstance(stop_off, bool):
        raise r.fail("safety.stop_on_particle_off_plate", f"must be true or false, got {stop_off!r}")
    safety = SafetyConfig(max_amplitude=r.number(safety_data, "max_amplitude", "safety.", required=True),
                          max_plays_per_episode=r.integer(safety_data, "max_plays_per_episode", "safety.",
                                                          EVAL_MAX_PLAYS),
                          stop_on_particle_off_plate=stop_off,
                          max_lost_frames=r.integer(safety_data, "max_lost_frames", "safety.",
                                                    DEFAULT_MAX_LOST_FRAMES))

    signal = _signal(r, data)
    notes = _played_notes(r, data, signal)
    _check_signal(r, signal, safety, notes)
    config = RigConfig(path=path, camera=camera, plate_size_mm=plate, corners_px=corners,
                       particle_diameter_mm=float(diameter), particle_polarity=polarity, signal=signal,
                       settle_ms=float(settle_ms), notes=notes, safety=safety, description=description)
    logger.info("rig %s: %s camera, %s signal at %g Hz, %d notes", path, camera.backend, signal.backend,
                signal.sample_rate_hz, len(notes))
    return config


def _camera(r: _Reader, data: Mapping[str, Any]) -> CameraConfig:
    raw = data.get("camera")
    if not isinstance(raw, Mapping):
        raise r.fail("camera", f"must be an object with a 'backend', got {raw!r}")
    backend = r.choice(raw, "backend", "camera.", CAMERA_BACKENDS)
    section = r.section(data, "camera", _CAMERA_KEYS[backend])
    fps = r.number(section, "fps", "camera.", required=backend != "replay")
    if backend == "virtual":
        return _virtual_camera(r, section, fps)
    if backend == "replay":
        folder = _relative_path(r, section, "recording", "a recording folder")
        if not folder.is_dir():
            raise r.fail("camera.recording", f"names no folder: {folder}")
        return CameraConfig(backend=backend, device=None, fps=fps, recording=folder)
    device = section.get("device", 0)
    if isinstance(device, bool) or not isinstance(device, int | str) or (isinstance(device, int) and device < 0) \
            or device == "":
        raise r.fail("camera.device", f"must be a camera index (0, 1, ...) or a URL or file, got {device!r}")
    exposure = r.number(section, "exposure_ms", "camera.")
    return CameraConfig(backend=backend, device=device, fps=fps, exposure_ms=exposure)


def _relative_path(r: _Reader, section: Mapping[str, Any], key: str, what: str) -> Path:
    """``section[key]``, a path relative to the folder of ``rig.json`` (or absolute)."""
    value = section.get(key)
    if not isinstance(value, str) or not value:
        raise r.fail(f"camera.{key}", f"must be the path of {what}, got {value!r}")
    return Path(value) if Path(value).is_absolute() else r.path.parent / value


def _virtual_camera(r: _Reader, section: Mapping[str, Any], fps: float | None) -> CameraConfig:
    """The ``virtual`` camera: the plate it follows (a model file or a reference plate's seed) and how it draws."""
    has_model, has_reference = section.get("plate_model") is not None, section.get("reference_plate") is not None
    if has_model == has_reference:
        raise r.fail("camera.plate_model", "or 'camera.reference_plate' (a seed) must be given, one of them"
                     if not has_model else "and 'camera.reference_plate' are both given: give one of them")
    model_path = reference = None
    if has_model:
        model_path = _relative_path(r, section, "plate_model", "a plate model")
        if not model_path.is_file():
            raise r.fail("camera.plate_model", f"names no file: {model_path}")
    else:
        reference = section["reference_plate"]
        if isinstance(reference, bool) or not isinstance(reference, int) or reference < 0:
            raise r.fail("camera.reference_plate", f"must be a seed (a whole number >= 0), got {reference!r}")
    frame_px = r.integer(section, "frame_px", "camera.", DEFAULT_FRAME_PX)
    if not MIN_FRAME_PX <= frame_px <= MAX_FRAME_PX:
        raise r.fail("camera.frame_px", f"must be {MIN_FRAME_PX}-{MAX_FRAME_PX} px (a frame of {MAX_FRAME_PX} px "
                                        f"takes {MAX_FRAME_PX**2 / 1e6:.0f} MB), got {frame_px}")
    seed = section.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise r.fail("camera.seed", f"must be a whole number >= 0, got {seed!r}")
    realtime = section.get("realtime", False)
    if not isinstance(realtime, bool):
        raise r.fail("camera.realtime", f"must be true or false, got {realtime!r}")
    return CameraConfig(backend="virtual", device=None, fps=fps, plate_model=model_path, reference_plate=reference,
                        frame_px=frame_px, look=r.choice(section, "look", "camera.", VIRTUAL_LOOKS, "realistic"),
                        seed=int(seed), realtime=realtime)


def _signal(r: _Reader, data: Mapping[str, Any]) -> SignalConfig:
    raw = r.section(data, "signal", _SIGNAL_KEYS)
    backend = r.choice(raw, "backend", "signal.", SIGNAL_BACKENDS)
    device = raw.get("device")
    if device is not None and (isinstance(device, bool) or not isinstance(device, int | str)):
        raise r.fail("signal.device", f"must be a device index or name, got {device!r}")
    channel = raw.get("channel")
    if backend == "sounddevice":
        channel = 1 if channel is None else channel
        if isinstance(channel, bool) or not isinstance(channel, int) or channel < 1:
            raise r.fail("signal.channel", f"must be a 1-based output channel number for sounddevice, got {channel!r}")
    elif backend == "nidaqmx" and (not isinstance(channel, str) or not channel):
        raise r.fail("signal.channel", f"must be a physical channel such as 'Dev1/ao0' for nidaqmx, got {channel!r}")
    amplitude = raw.get("amplitude")
    if isinstance(amplitude, list):
        amplitude = tuple(r.check_number(value, f"signal.amplitude[{k}]") for k, value in enumerate(amplitude))
    elif amplitude is not None:
        amplitude = r.number(raw, "amplitude", "signal.")
    rate = r.number(raw, "sample_rate_hz", "signal.", required=True)
    assert rate is not None
    return SignalConfig(backend=backend, device=device, channel=channel, sample_rate_hz=rate,
                        ramp_ms=float(r.number(raw, "ramp_ms", "signal.", DEFAULT_RAMP_MS, positive=False) or 0.0),
                        amplitude=amplitude, duration_ms=r.number(raw, "duration_ms", "signal."))


def _played_notes(r: _Reader, data: Mapping[str, Any], signal: SignalConfig) -> pd.DataFrame:
    """The note table of ``rig.json`` (as ``recording.json`` reads it) with the amplitude and duration played."""
    notes = notes_from_info(data, r.path).copy()
    given = data.get("notes") or []
    entries = [e for e in given if isinstance(e, Mapping)]
    for key in ("amplitude", "duration_ms"):
        if getattr(signal, key) is not None and any(e.get(key) is not None for e in entries):
            raise r.fail(f"signal.{key}", f"and the note table's '{key}' are both given: give one of them")
    if isinstance(signal.amplitude, tuple):
        if len(signal.amplitude) != len(notes):
            raise r.fail("signal.amplitude", f"lists {len(signal.amplitude)} amplitudes for {len(notes)} notes")
        notes["amplitude"] = np.asarray(signal.amplitude, dtype=float)
    elif signal.amplitude is not None:
        notes["amplitude"] = float(signal.amplitude)
    if signal.duration_ms is not None:
        notes["duration_ms"] = float(signal.duration_ms)
    for _, row in notes.iterrows():
        where = f"note {row['name']!r}"
        amp, dur, freq = float(row["amplitude"]), float(row["duration_ms"]), float(row["frequency_hz"])
        if not (math.isfinite(freq) and freq > 0):
            raise r.fail("notes", f"{where} needs a positive frequency_hz, got {row['frequency_hz']!r}")
        if math.isnan(amp):
            raise r.fail("signal.amplitude", f"is required: {where} has no amplitude in the note table")
        if not (math.isfinite(amp) and amp > 0):
            raise r.fail("notes", f"{where} needs a positive amplitude, got {amp!r}")
        if not (math.isfinite(dur) and dur > 0):
            raise r.fail("notes", f"{where} needs a positive duration_ms, got {dur!r}")
    return notes


def _check_signal(r: _Reader, signal: SignalConfig, safety: SafetyConfig, notes: pd.DataFrame) -> None:
    """The checks across sections: amplitudes within the limits, the ramp within the play, the sample rate."""
    backend_max = _BACKEND_MAX_AMPLITUDE.get(signal.backend)
    if backend_max is not None and safety.max_amplitude > backend_max:
        raise r.fail("safety.max_amplitude", f"must be at most {backend_max:g} for the {signal.backend} backend, "
                                             f"got {safety.max_amplitude:g}")
    loudest = int(notes["amplitude"].to_numpy().argmax())
    amp = float(notes["amplitude"].iloc[loudest])
    if amp > safety.max_amplitude:
        key = "signal.amplitude" if signal.amplitude is not None else "notes"
        raise r.fail(key, f"gives note {notes['name'].iloc[loudest]!r} amplitude {amp:g}, above "
                          f"'safety.max_amplitude' {safety.max_amplitude:g}")
    shortest = float(notes["duration_ms"].min())
    if signal.ramp_ms >= shortest / 2:
        raise r.fail("signal.ramp_ms", f"must be shorter than half the shortest play ({shortest:g} ms), got "
                                       f"{signal.ramp_ms:g}")
    highest = int(notes["frequency_hz"].to_numpy().argmax())
    f_max = float(notes["frequency_hz"].iloc[highest])
    if signal.sample_rate_hz < MIN_SAMPLES_PER_CYCLE * f_max:
        raise r.fail("signal.sample_rate_hz", f"must be at least {MIN_SAMPLES_PER_CYCLE:g} x the highest note "
                                              f"({notes['name'].iloc[highest]}, {f_max:.2f} Hz) = "
                                              f"{MIN_SAMPLES_PER_CYCLE * f_max:.0f} Hz, got {signal.sample_rate_hz:g}")
