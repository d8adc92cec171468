"""The looks of the synthetic camera (:class:`CameraLook`: the realistic look calibrated on real footage, and the
clean one) and the pieces of its static scene: smooth noise, the plate's mask, the clean look's background, and
per-ball random numbers that do not depend on the order the balls are drawn in.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_LOOK", "LOOKS", "POLARITIES", "REALISTIC_NOISE", "SHADOWED_LIGHT", "CameraLook"]

logger = logging.getLogger(__name__)


#: The look ``chladni synth-recording`` draws unless told otherwise.
DEFAULT_LOOK = "realistic"


#: The looks a :class:`SyntheticCamera` can draw.
LOOKS = ("realistic", "clean")


#: Balls brighter than the plate (the lab's camera) or darker.
POLARITIES = ("bright", "dark")


#: Sensor noise of the realistic look in ``synth_recording``: as little as the real footage's plate varies
#: (docs/recording-format.md, "Calibration of the realistic look").
REALISTIC_NOISE = {"read_noise_dn": 0.9, "shot_noise_gain": 0.01}


#: A ball whose ring gets less than this share of the ring light (its neighbours' shadows) counts as shadowed.
SHADOWED_LIGHT = 0.75


@dataclass(frozen=True)
class CameraLook:
    """Options of a :class:`SyntheticCamera` (keyword ``look_options``); lengths relative to the ball unless named."""

    plate_fill: float = 0.86
    """Share of the frame width the plate spans (when the corners are not given)."""
    tilt: float = 0.015
    """Size of the perspective distortion of the corners, share of the frame."""
    exposure: float = 0.5
    """Exposure time as a share of the frame interval (motion blur from ``previous_xy_mm``)."""
    exposure_samples: int = 4
    """Sub-exposures drawn for motion blur."""
    diameter_spread: float = 0.05
    """Relative spread of ball diameters the drawing patch must hold (4 spreads)."""
    read_noise_dn: float = 1.8
    """Read noise, DN (the realistic look of ``synth_recording`` uses :data:`REALISTIC_NOISE`)."""
    shot_noise_gain: float = 0.03
    """Shot-noise variance per grey level, DN."""
    # The realistic look (ignored by "clean").
    polarity: str = "bright"
    """``bright`` balls on a dark plate (the lab's camera) or ``dark`` balls on a bright plate."""
    plate_level: float = 0.085
    """Plate brightness at the centre of the frame, share of full scale (0-1)."""
    ring_level: float = 0.86
    """Peak brightness of an unshadowed ring of a ball of mean brightness, share of full scale."""
    centre_level: float = 0.0
    """Brightness in the middle of a ball relative to its ring's peak (about the plate's: the centre reflects
    the dark surroundings)."""
    ring_radius: float = 0.72
    """Radius of the ring's brightest circle, share of the ball's radius."""
    ring_width: float = 0.30
    """Gaussian sigma of the ring's cross-section, share of the ball's radius."""
    brightness_spread: float = 0.30
    """Standard deviation of the log of the balls' ring brightness."""
    uneven_mean: float = 0.20
    """Mean one-sided variation of the ring's brightness around it (its first harmonic over its mean; Rayleigh
    distributed over the balls)."""
    uneven_max: float = 0.6
    """Largest one-sided variation."""
    roll_turns: float = 0.3
    """Turns of the uneven side per circumference rolled."""
    shadow: float = 0.25
    """How much a touching neighbour dims the side of the ring facing it (0: no shadows)."""
    dust: int = 0
    """Dust specks on the plate (they never move)."""
    dust_size_mm: tuple[float, float] = (0.12, 0.22)
    """Range of the specks' diameters, mm (1.2-2.2 px at 10 px/mm)."""
    dust_level: tuple[float, float] = (0.35, 0.8)
    """Range of the specks' brightness relative to a ring's peak (a dim ball's)."""
    gradient: float = 1.25
    """Change of the plate's brightness across the frame, share of its level at the centre (scattered light
    from the LED strip on one side; the balls' light does not follow it)."""
    vignetting: float = 0.15
    """Fall-off of all light from the centre to the frame's corners."""
    texture: float = 0.03
    """Relative standard deviation of the plate's texture."""
    blur_px: float = 0.0
    """Gaussian sigma of the optics' blur, pixels (the realistic look's ring already has the width calibrated on
    real footage, ``ring_width``)."""


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    import cv2

    noise = rng.standard_normal(shape).astype(np.float32)
    out = cv2.GaussianBlur(noise, (0, 0), sigma)
    return out / (out.std() + 1e-12)


def _plate_mask(size: int, corners: np.ndarray) -> np.ndarray:
    import cv2

    mask = np.zeros((size, size), np.uint8)
    cv2.fillConvexPoly(mask, np.round(corners * 16).astype(np.int32), 255, lineType=cv2.LINE_AA, shift=4)
    return mask.astype(np.float32) / 255.0


def _clean_background(size: int, corners: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Reflectance (0-1) of the scene without balls, and the illumination map, both (size, size) float32."""
    import cv2

    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    inside = _plate_mask(size, corners)
    texture = 0.012 * _smooth_noise(rng, (size, size), 1.2) + 0.010 * _smooth_noise(rng, (size, size), 6.0)
    # A few faint polishing scratches on the plate.
    scratches = np.zeros((size, size), np.float32)
    for _ in range(6):
        p0 = rng.uniform(0, size, 2)
        p1 = p0 + rng.normal(0, size / 4, 2)
        cv2.line(scratches, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 1.0, 1, cv2.LINE_AA)
    plate = 0.34 + texture + 0.015 * cv2.GaussianBlur(scratches, (0, 0), 0.7)
    mount = 0.12 + 0.02 * _smooth_noise(rng, (size, size), 3.0)
    reflectance = inside * plate + (1 - inside) * mount
    # Ring light: bright rim, falling off towards the corners, with a slight tilt of the light.
    c = (size - 1) / 2
    r = np.hypot(xx - c, yy - c) / (size / 2)
    g = rng.normal(0, 1, 2)
    illum = (1.0 - 0.22 * r**2 + 0.06 * (g[0] * (xx - c) + g[1] * (yy - c)) / size
             + 0.05 * np.exp(-((r - 0.75) ** 2) / 0.02))
    return reflectance.astype(np.float32), illum.astype(np.float32)


def _unit_hash(ids: np.ndarray, seed: int, salt: int) -> np.ndarray:
    """Uniform numbers in [0, 1) that depend only on (id, seed, salt): a ball keeps its looks in every frame."""
    with np.errstate(over="ignore"):
        z = (np.asarray(ids, np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
             + np.uint64((seed * 1_000_003 + salt * 7919) & 0xFFFFFFFFFFFFFFFF))
        # splitmix64 finaliser.
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)
