"""Stage 1a: recordings, the camera's frames of a plate, its plays and its geometry, and synthetic ones.

:mod:`.folder` (a recording folder: ``recording.json``, the plays, the frames; see
``docs/recording-format.md``), :mod:`.homography` (pixels to millimetres), :mod:`.frames` (frame
sources: a video or image pairs), :mod:`.camera` and :mod:`.look` (the synthetic camera and its looks),
:mod:`.clusters` (packed and touching balls), :mod:`.synthetic` (a synthetic recording of a truth plate).
"""

from __future__ import annotations

from .camera import SyntheticCamera
from .clusters import cluster_frames, separate_balls, touching_mask
from .folder import (
    DEFAULT_PARTICLE_DIAMETER_MM,
    PAIR_PATTERN,
    PLAYS_COLUMNS,
    RECORDING_FORMAT_VERSION,
    Recording,
    load_json,
    notes_from_info,
    open_recording,
    pair_filename,
    plate_size_from_info,
    read_plays,
)
from .frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES, FrameSource
from .homography import corner_list, homography, mm_to_px, px_to_mm
from .look import DEFAULT_LOOK, LOOKS, POLARITIES, REALISTIC_NOISE, SHADOWED_LIGHT, CameraLook
from .synthetic import (
    DUST_FILE,
    MAX_DUST,
    TRUTH_FILE,
    SynthRecordingParameters,
    camera_options,
    frame_size_px,
    max_particles,
    synth_recording,
)

__all__ = [
    "DEFAULT_LOOK",
    "DEFAULT_PARTICLE_DIAMETER_MM",
    "DUST_FILE",
    "IMAGE_SUFFIXES",
    "LOOKS",
    "MAX_DUST",
    "PAIR_PATTERN",
    "PLAYS_COLUMNS",
    "POLARITIES",
    "REALISTIC_NOISE",
    "RECORDING_FORMAT_VERSION",
    "SHADOWED_LIGHT",
    "TRUTH_FILE",
    "VIDEO_SUFFIXES",
    "CameraLook",
    "FrameSource",
    "Recording",
    "SynthRecordingParameters",
    "SyntheticCamera",
    "camera_options",
    "cluster_frames",
    "corner_list",
    "frame_size_px",
    "homography",
    "load_json",
    "max_particles",
    "mm_to_px",
    "notes_from_info",
    "open_recording",
    "pair_filename",
    "plate_size_from_info",
    "px_to_mm",
    "read_plays",
    "separate_balls",
    "synth_recording",
    "touching_mask",
]
