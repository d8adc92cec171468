"""The real loop: a camera, a signal output and a live tracker behind :class:`chladni_models.simulation.env.Rig`, on a
real plate or on the virtual rig (a simulated plate seen by the synthetic camera).

A rig is a camera over a Chladni plate and a signal output driving its piezo. Its configuration, ``rig.json``
(``docs/rig.md``), names the camera, the plate's geometry and particles (the keys of ``recording.json``), the signal
output, the settle time after a play, the note table and the safety limits. :func:`open_rig` builds the rig;
``PlateEnv(rig=open_rig(config, session=DIR), ...)`` is the Gymnasium environment on it, and every session is a
recording that ``chladni fit-video`` refits the plate model from.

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

camera
    The :class:`Camera` protocol and its backends :class:`OpenCVCamera` (devices, files, streams) and
    :class:`ReplayCamera` (a recording played back as if live), chosen by :func:`open_camera`.
mismatch
    :class:`MismatchMonitor` and :class:`MonitoredRig`: each observed play against the plate model a controller
    plans on; a plate that does not behave like the model is noticed within a few tens of plays.
live
    :class:`LiveTracker`: frames to the positions of the P controlled particles in plate mm (the project's
    detector in a window around their last positions, the homography, an optimal assignment for identities).
session
    :class:`SessionWriter`: every rig session written as a recording, play by play.
virtual
    :class:`VirtualPlate`, :class:`VirtualCamera`, :class:`VirtualOutput`: the parts of the virtual rig.
rigs
    :class:`CameraRig` and :class:`VirtualRig`, the :class:`chladni_models.simulation.env.Rig` of a real or a
    virtual plate, and :func:`open_rig`, which builds one from a :class:`RigConfig`.

Nothing here has run on hardware yet (see ``docs/rig.md``).
"""

from chladni_models.rig.camera import Camera, OpenCVCamera, ReplayCamera, open_camera
from chladni_models.rig.config import (
    CAMERA_BACKENDS,
    DEFAULT_FRAME_PX,
    DEFAULT_MAX_LOST_FRAMES,
    DEFAULT_RAMP_MS,
    DEFAULT_SETTLE_MS,
    RIG_FORMAT_VERSION,
    VIRTUAL_LOOKS,
    CameraConfig,
    RigConfig,
    SafetyConfig,
    SignalConfig,
    read_rig_config,
)
from chladni_models.rig.live import DEFAULT_GATE_MM, LiveTracker, TrackState
from chladni_models.rig.mismatch import MISMATCH_THRESHOLD, MismatchMonitor, MonitoredRig
from chladni_models.rig.rigs import CameraRig, VirtualRig, ask_operator, open_rig, rig_plate_model
from chladni_models.rig.session import (
    PLAYS_FILE,
    TRACKER_COLUMNS,
    TRACKER_FILE,
    SessionWriter,
    check_session_folder,
    repair_session,
)
from chladni_models.rig.signal import (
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
from chladni_models.rig.virtual import VirtualCamera, VirtualOutput, VirtualPlate

__all__ = [
    "CAMERA_BACKENDS",
    "DEFAULT_FRAME_PX",
    "DEFAULT_GATE_MM",
    "DEFAULT_MAX_LOST_FRAMES",
    "DEFAULT_RAMP_MS",
    "DEFAULT_SETTLE_MS",
    "MIN_SAMPLES_PER_CYCLE",
    "MISMATCH_THRESHOLD",
    "PLAYS_FILE",
    "RIG_FORMAT_VERSION",
    "SIGNAL_BACKENDS",
    "TRACKER_COLUMNS",
    "TRACKER_FILE",
    "VIRTUAL_LOOKS",
    "Camera",
    "CameraConfig",
    "CameraRig",
    "LiveTracker",
    "MismatchMonitor",
    "MonitoredRig",
    "NidaqmxOutput",
    "NullOutput",
    "OpenCVCamera",
    "PlayRecord",
    "ReplayCamera",
    "RigConfig",
    "SafetyConfig",
    "SessionWriter",
    "SignalConfig",
    "SignalOutput",
    "SoundDeviceOutput",
    "TrackState",
    "VirtualCamera",
    "VirtualOutput",
    "VirtualPlate",
    "VirtualRig",
    "ask_operator",
    "check_session_folder",
    "open_camera",
    "open_rig",
    "open_signal_output",
    "read_rig_config",
    "repair_session",
    "rig_plate_model",
    "tone",
]
