"""The real loop's first pieces: the rig's configuration and the backends that play notes on the plate.

A rig is a camera over a Chladni plate and a signal output driving its piezo. Its configuration, ``rig.json``
(``docs/rig.md``), names the camera, the plate's geometry and particles (the keys of ``recording.json``), the signal
output, the settle time after a play, the note table and the safety limits.

Modules
-------
config
    :class:`RigConfig` (:class:`CameraConfig`, :class:`SignalConfig`, :class:`SafetyConfig`) and
    :func:`read_rig_config`, which validates every key with one-line errors.
signal
    :func:`tone` (the waveform of a play), the :class:`SignalOutput` protocol and its backends
    :class:`NullOutput`, :class:`SoundDeviceOutput` (``[audio]`` extra) and :class:`NidaqmxOutput` (``[daq]``
    extra), chosen by :func:`open_signal_output`. The driver libraries are imported only when their backend is
    opened.

What comes next: camera backends (OpenCV, then the virtual camera of ``camera.plate_model``), a live tracker of the
frames, a ``CameraRig`` and a ``VirtualRig`` behind ``chladni_models.envs``' ``Rig`` seam, and the commands that
run them. Nothing here has run on hardware yet (see ``docs/rig.md``).
"""

from .config import (
    CAMERA_BACKENDS,
    DEFAULT_MAX_LOST_FRAMES,
    DEFAULT_RAMP_MS,
    DEFAULT_SETTLE_MS,
    RIG_FORMAT_VERSION,
    CameraConfig,
    RigConfig,
    SafetyConfig,
    SignalConfig,
    read_rig_config,
)
from .signal import (
    MIN_SAMPLES_PER_CYCLE,
    SIGNAL_BACKENDS,
    NidaqmxOutput,
    NullOutput,
    PlayRecord,
    SignalOutput,
    SoundDeviceOutput,
    open_signal_output,
    tone,
)

__all__ = [
    "CAMERA_BACKENDS",
    "DEFAULT_MAX_LOST_FRAMES",
    "DEFAULT_RAMP_MS",
    "DEFAULT_SETTLE_MS",
    "MIN_SAMPLES_PER_CYCLE",
    "RIG_FORMAT_VERSION",
    "SIGNAL_BACKENDS",
    "CameraConfig",
    "NidaqmxOutput",
    "NullOutput",
    "PlayRecord",
    "RigConfig",
    "SafetyConfig",
    "SignalConfig",
    "SignalOutput",
    "SoundDeviceOutput",
    "open_signal_output",
    "read_rig_config",
    "tone",
]
