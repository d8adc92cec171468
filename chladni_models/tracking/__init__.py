"""Particle tracking: sub-pixel detection of the balls in every frame and linking them into tracks.

Detection follows trackpy's recipe (Crocker & Grier): a band-pass (Gaussian of ``noise_size`` minus a box
of 1.7 ball diameters) removes the uneven lighting, the texture and the sensor noise; local maxima above a
calibrated threshold are the candidates; each is refined to sub-pixel precision by an iterated,
intensity-weighted centroid in a circular mask. Unlike trackpy the mask is anti-aliased and re-centred on
the sub-pixel estimate, which removes most of the pixel-locking bias; balls of 7 px and more are first found
on a 2x-downsampled band-pass and the full-resolution band-pass is evaluated only in patches around them;
everything is vectorised over the balls of a frame, which makes it much faster than trackpy's ``locate``, at a
lower RMS error (measured in ``docs/recording-format.md``, "Tracks table", and ``docs/benchmarks.md``, "Tracking").

Balls that image as rings (the lab's camera: a bright ring with a darker centre whose uneven brightness turns
as the ball rolls) are located by their geometry instead: the calibration learns their radial profile from the
recording, a matched filter gives one candidate per ball (two for touching balls, dim shadowed ones inside
clusters too), and each is located by fitting the profile along rays, which an uneven brightness does not move
(:mod:`.geometry`, :mod:`.rings`); dust specks fail the shape tests. Filled discs keep the centroid.

Videos are linked by a nearest-neighbour linker with memory whose ambiguous subnetworks are solved by a
minimum-cost assignment (the tracks of trackpy's ``link``, at a fraction of its cost); the lab's before/after
image pairs by a predictive Hungarian assignment, as balls move up to a few mm between the two images.

The tracks table (see ``docs/recording-format.md``) has columns ``frame, particle, x_px, y_px, x_mm, y_mm,
mass, size, recording``. Pixel coordinates ``(x_px, y_px)`` are full-frame, with their origin at the centre
of the top-left pixel, x right, y down; ``size`` is the radius of gyration in pixels; ``x_mm, y_mm`` are
plate coordinates through the recording's homography.

Modules
-------
detection
    :class:`DetectionParameters`, the band-pass, the sub-pixel refinement, the centroid detector and
    :func:`detection_parameters`.
detect
    :func:`make_detector` (geometry or centroid), :func:`detect_frame` and :func:`detect_frames` (with its worker
    processes).
calibration
    :func:`calibrate`: the balls' profile (rings), the detection thresholds and minimum mass from a few frames.
geometry
    Detection by geometry: the matched filter, the ray fit, the shape tests, :func:`learn_geometry`.
rings
    The radial profile of a ball and :class:`RingRefiner`, the vectorised ray fit of it.
linking
    :func:`link_video` and :func:`link_pairs`, the two linkers, and :func:`predictive_match`, the match of two
    images where balls move far.
footage
    :func:`read_footage`, the lab's published GIFs with their overlays painted over, and :func:`ball_counts`, the
    balls per frame with those an opaque overlay hides.
core
    :data:`TRACK_COLUMNS`, :func:`track` and :func:`track_recording`: calibration, detection and linking of a
    whole recording into the tracks table.
"""

from chladni_models.tracking.calibration import calibrate as calibrate
from chladni_models.tracking.core import TRACK_COLUMNS, track, track_recording
from chladni_models.tracking.detect import detect_frame, detect_frames, make_detector
from chladni_models.tracking.detection import DetectionParameters, detection_parameters
from chladni_models.tracking.footage import ball_counts, overlay_free_frames, read_footage
from chladni_models.tracking.linking import link_pairs, link_video, predictive_match

__all__ = [
    "TRACK_COLUMNS",
    "DetectionParameters",
    "ball_counts",
    "detect_frame",
    "detect_frames",
    "detection_parameters",
    "link_pairs",
    "link_video",
    "make_detector",
    "overlay_free_frames",
    "predictive_match",
    "read_footage",
    "track",
    "track_recording",
]
