"""Detection of the balls in a frame, with trackpy's recipe (Crocker & Grier) made faster and more precise.

A band-pass (Gaussian of ``noise_size`` minus a box of 1.7 ball diameters) removes the uneven lighting, the
texture and the sensor noise; local maxima above a calibrated threshold (:mod:`.calibration`) are the
candidates; each is refined to sub-pixel precision by an iterated, intensity-weighted centroid in a
circular, anti-aliased mask re-centred on the sub-pixel estimate. Balls of 7 px and more are first found on
a 2x-downsampled band-pass and the full-resolution band-pass is evaluated only in patches around them.

Balls that image as rings are located by their geometry instead (:mod:`.geometry`, :mod:`.rings`), once
:func:`calibrate` has learnt their profile; :mod:`.detect` picks the detector and runs it over frames.

Functions
---------
detection_parameters
    The parameters for a recording, from its particle diameter and image scale.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from chladni_models.recordings.folder import Recording

__all__ = ["DetectionParameters", "detection_parameters"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DetectionParameters:
    """How balls are found in a frame (lengths in pixels, intensities in grey levels of the band-pass)."""

    diameter_px: float
    """Nominal ball diameter in the image."""
    noise_size_px: float = 1.0
    """Standard deviation of the Gaussian that removes pixel noise."""
    smoothing_size_px: int = 0
    """Width of the box whose mean is subtracted (the background), odd; 0: chosen from the diameter."""
    mask_radius_px: float = 0.0
    """Radius of the centroid mask; 0: chosen from the diameter."""
    separation_px: float = 0.0
    """Two maxima closer than this are one ball; 0: chosen from the diameter."""
    threshold: float = 0.0
    """Smallest band-passed peak value of a ball; 0: calibrated on the recording's first frames."""
    min_mass: float = 0.0
    """Smallest integrated band-passed brightness of a ball; 0: calibrated."""
    dark: bool = False
    """Balls darker than the plate."""
    refine_iterations: int = 3
    coarse_threshold: float = 0.0
    """Candidate threshold on the 2x-downsampled band-pass (balls of 7 px and more are first found there and
    the full-resolution band-pass is evaluated only around them); 0: calibrated."""
    locate: str = "auto"
    """How a ball is located: ``geometry`` (its learnt radial profile fitted along rays, see :mod:`.rings`),
    ``centroid`` (the intensity centroid of trackpy's recipe) or ``auto`` (geometry once :func:`calibrate`
    has learnt a profile, the centroid before)."""
    profile: tuple[float, ...] = ()
    """The balls' radial profile in the frame without its background, smoothed by ``noise_size_px``, at steps
    of :data:`.rings.PROFILE_STEP_PX` from the centre, maximum 1; learnt by :func:`calibrate` (rings only:
    filled discs keep the centroid, which is more precise for them)."""
    fine_profile: tuple[float, ...] = ()
    """The same with almost no smoothing (the final, most precise fit)."""
    min_score: float = 0.0
    """Smallest correlation of a ball's image with the profile (rejects dust specks and scratches)."""
    min_amplitude: float = 0.0
    """Smallest median amplitude of a ball's profile along its rays, band-pass units (a dust speck lights one or
    two rays, a shadowed ball in a cluster all of them dimly); learnt by :func:`calibrate`."""
    radius_tolerance_px: float = 0.0
    """Largest difference of a ball's fitted edge radius from the profile's; 0: chosen from the diameter."""

    @property
    def geometry(self) -> bool:
        """Balls are located by their learnt profile (:mod:`.rings`)."""
        return self.locate != "centroid" and bool(self.profile) and bool(self.fine_profile)

    def resolved(self) -> DetectionParameters:
        """A copy with every automatic (0) size parameter filled in from the diameter."""
        d = self.diameter_px
        # A box of 1.7 diameters: wide enough to hold the ball, narrow enough to follow the texture and keep
        # neighbours out, so it locates more precisely than trackpy's habitual 2-3 diameters (measured in
        # docs/recording-format.md, "Tracks table").
        box = self.smoothing_size_px or max(2 * math.ceil(2 * self.noise_size_px) + 3, int(1.7 * d))
        box += 1 - box % 2
        return dataclasses.replace(self, smoothing_size_px=box, mask_radius_px=self.mask_radius_px or (d / 2 + 1.5),
                                   separation_px=self.separation_px or max(2.0, 0.8 * d))


def _bandpass(image: np.ndarray, p: DetectionParameters) -> np.ndarray:
    import cv2

    img = image.astype(np.float32)
    if p.dark:
        img = 255.0 - img
    smooth = cv2.GaussianBlur(img, (0, 0), p.noise_size_px, borderType=cv2.BORDER_REFLECT)
    background = cv2.boxFilter(img, cv2.CV_32F, (p.smoothing_size_px, p.smoothing_size_px),
                               borderType=cv2.BORDER_REFLECT)
    bp = cv2.subtract(smooth, background)
    return cv2.max(bp, 0.0)


class _Refiner:
    """Vectorised centroid refinement in a circular, anti-aliased mask."""

    def __init__(self, p: DetectionParameters) -> None:
        self.p = p
        self.rm = float(p.mask_radius_px)
        self.m = math.ceil(self.rm) + 1
        k = np.arange(-self.m, self.m + 1, dtype=np.float32)
        self.oy, self.ox = np.meshgrid(k, k, indexing="ij")
        self.hard = (self.ox**2 + self.oy**2 <= self.rm**2).astype(np.float32)

    #: Largest integer re-centring, px (the patches carry this margin).
    SHIFT = 2

    @property
    def big_half(self) -> int:
        """Half-size of the patches :meth:`refine_patches` takes."""
        return self.m + self.SHIFT

    def refine(self, bp: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> tuple[np.ndarray, ...]:
        """Refine candidates at integer ``(ys, xs)`` of a band-passed image; see :meth:`refine_patches`."""
        big = self.big_half
        pad = np.pad(bp, big, mode="constant")
        k = np.arange(-big, big + 1)
        iy = ys.astype(np.int64)
        ix = xs.astype(np.int64)
        patches = pad[(iy + big)[:, None, None] + k[None, :, None], (ix + big)[:, None, None] + k[None, None, :]]
        return self.refine_patches(patches, iy, ix)

    def refine_patches(self, patches: np.ndarray, iy: np.ndarray, ix: np.ndarray) -> tuple[np.ndarray, ...]:
        """Sub-pixel centroids from band-passed patches (n, 2B+1, 2B+1) centred on integer ``(iy, ix)``.

        Returns x, y (px, in the coordinates of ``ix, iy``), mass, size (radius of gyration, px) and the
        peak band-passed value of each candidate.
        """
        m = self.m
        big = self.big_half
        n = len(iy)
        k = np.arange(-m, m + 1)
        rows = np.arange(n)[:, None, None]
        sx = np.zeros(n, np.int64)
        sy = np.zeros(n, np.int64)

        def gather() -> np.ndarray:
            r = (big + sy)[:, None, None] + k[None, :, None]
            c = (big + sx)[:, None, None] + k[None, None, :]
            return patches[rows, r, c]

        # Integer re-centring, as trackpy does, while the centroid is more than half a pixel off.
        for _ in range(self.SHIFT + 1):
            patch = gather()
            wgt = patch * self.hard
            tot = wgt.sum(axis=(1, 2)) + 1e-12
            cx = (wgt * self.ox).sum(axis=(1, 2)) / tot
            cy = (wgt * self.oy).sum(axis=(1, 2)) / tot
            moving = (np.abs(cx) > 0.6) | (np.abs(cy) > 0.6)
            if not moving.any():
                break
            sx = np.clip(sx + np.where(moving, np.round(cx).astype(np.int64), 0), -self.SHIFT, self.SHIFT)
            sy = np.clip(sy + np.where(moving, np.round(cy).astype(np.int64), 0), -self.SHIFT, self.SHIFT)
        else:
            patch = gather()
        # Sub-pixel: an anti-aliased mask centred on the current estimate (removes pixel locking).
        for _ in range(self.p.refine_iterations):
            dx = self.ox[None] - cx[:, None, None]
            dy = self.oy[None] - cy[:, None, None]
            soft = np.clip(self.rm + 0.5 - np.sqrt(dx * dx + dy * dy), 0.0, 1.0)
            wgt = patch * soft
            tot = wgt.sum(axis=(1, 2)) + 1e-12
            cx = (wgt * self.ox).sum(axis=(1, 2)) / tot
            cy = (wgt * self.oy).sum(axis=(1, 2)) / tot
        dx = self.ox[None] - cx[:, None, None]
        dy = self.oy[None] - cy[:, None, None]
        size = np.sqrt((wgt * (dx * dx + dy * dy)).sum(axis=(1, 2)) / tot)
        return ix + sx + cx, iy + sy + cy, tot, size, patch.max(axis=(1, 2))


class _LocalBandpass:
    """The band-pass of :func:`_bandpass`, evaluated only in patches around candidates (vectorised)."""

    def __init__(self, p: DetectionParameters, half: int) -> None:
        import cv2

        self.half = half
        self.g = math.ceil(4 * p.noise_size_px)
        self.kernel = cv2.getGaussianKernel(2 * self.g + 1, p.noise_size_px, cv2.CV_32F).ravel()
        self.b = p.smoothing_size_px // 2
        self.reach = half + max(self.g, self.b)
        self.dark = p.dark

    def patches(self, image: np.ndarray, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
        """Band-passed patches (n, 2 half + 1, 2 half + 1) centred on ``(iy, ix)`` of the full image."""
        r = self.reach
        h, w = image.shape
        k = np.arange(-r, r + 1)
        if len(iy) and (iy.min() < r or ix.min() < r or iy.max() >= h - r or ix.max() >= w - r):
            image = np.pad(image, r, mode="reflect")
            iy, ix = iy + r, ix + r
        win = image[iy[:, None, None] + k[None, :, None], ix[:, None, None] + k[None, None, :]].astype(np.float32)
        if self.dark:
            win = 255.0 - win
        g, b, half = self.g, self.b, self.half
        size = 2 * r + 1
        gx = sum(self.kernel[t] * win[:, :, t:t + size - 2 * g] for t in range(2 * g + 1))
        gxy = sum(self.kernel[t] * gx[:, t:t + size - 2 * g, :] for t in range(2 * g + 1))
        c = r - g
        smooth = gxy[:, c - half:c + half + 1, c - half:c + half + 1]
        s = np.cumsum(win, axis=2, dtype=np.float64)
        s = np.concatenate([np.zeros((*s.shape[:2], 1)), s], axis=2)
        bx = s[:, :, 2 * b + 1:] - s[:, :, :-2 * b - 1]
        s = np.cumsum(bx, axis=1)
        s = np.concatenate([np.zeros((s.shape[0], 1, s.shape[2])), s], axis=1)
        box = (s[:, 2 * b + 1:, :] - s[:, :-2 * b - 1, :]) / (2 * b + 1) ** 2
        c = r - b
        box = box[:, c - half:c + half + 1, c - half:c + half + 1]
        return np.maximum(smooth - box.astype(np.float32), 0.0)


def detection_parameters(recording: Recording, **overrides: Any) -> DetectionParameters:
    """Detection parameters for a recording, from its particle diameter and image scale."""
    base = DetectionParameters(diameter_px=recording.particle_diameter_mm * recording.px_per_mm,
                               dark=recording.info.get("particle_polarity", "bright") == "dark")
    return dataclasses.replace(base, **overrides).resolved()


def _plate_mask(recording: Recording, p: DetectionParameters) -> tuple[np.ndarray, tuple[slice, slice]]:
    """Mask (uint8) of the plate region grown by a ball radius, and the bounding-box slices of the frame."""
    import cv2

    height, width = recording.frames.shape
    corners = recording.corners_px
    centre = corners.mean(axis=0)
    grow = p.diameter_px / 2 + 1
    grown = centre + (corners - centre) * (1 + grow / np.linalg.norm(corners - centre, axis=1))[:, None]
    x0 = max(0, int(np.floor(grown[:, 0].min())) - p.smoothing_size_px)
    x1 = min(width, int(np.ceil(grown[:, 0].max())) + p.smoothing_size_px + 1)
    y0 = max(0, int(np.floor(grown[:, 1].min())) - p.smoothing_size_px)
    y1 = min(height, int(np.ceil(grown[:, 1].max())) + p.smoothing_size_px + 1)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillConvexPoly(mask, np.round((grown - [x0, y0]) * 16).astype(np.int32), 1, shift=4)
    return mask, (slice(y0, y1), slice(x0, x1))


class _Detector:
    def __init__(self, p: DetectionParameters, mask: np.ndarray | None = None,
                 roi: tuple[slice, slice] | None = None) -> None:
        import cv2

        self.p = p
        self.mask = mask
        self.roi = roi
        s = round(p.separation_px)
        s += 1 - s % 2
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (max(3, s), max(3, s)))
        self.refiner = _Refiner(p)
        self.mask255 = None if mask is None else (mask.astype(bool) * 255).astype(np.uint8)
        # Coarse-to-fine for balls of 7 px and more: candidates on the 2x-downsampled band-pass.
        self.coarse = p.diameter_px >= 7.0
        if self.coarse:
            self.local = _LocalBandpass(p, self.refiner.big_half)
            box = max(3, int(1.7 * p.diameter_px / 2))
            self.coarse_box = box + 1 - box % 2
            sc = max(3, round(p.separation_px / 2))
            sc += 1 - sc % 2
            self.coarse_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (sc, sc))
            self.coarse_mask = None

    def coarse_bandpass(self, image: np.ndarray) -> np.ndarray:
        """Band-pass of the 2x-downsampled plate region (box of 1.7 half-diameters subtracted)."""
        import cv2

        sub = image[self.roi] if self.roi is not None else image
        # Even sizes: an exact 2x area reduction takes OpenCV's fast path.
        sub = sub[: sub.shape[0] - sub.shape[0] % 2, : sub.shape[1] - sub.shape[1] % 2]
        small = cv2.resize(sub, (sub.shape[1] // 2, sub.shape[0] // 2), interpolation=cv2.INTER_AREA)
        small = small.astype(np.float32)
        if self.p.dark:
            small = 255.0 - small
        bg = cv2.boxFilter(small, cv2.CV_32F, (self.coarse_box, self.coarse_box), borderType=cv2.BORDER_REFLECT)
        return cv2.max(cv2.subtract(small, bg), 0.0)

    def coarse_candidates(self, bpc: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """Full-image integer positions of the coarse candidates."""
        import cv2

        dil = cv2.dilate(bpc, self.coarse_kernel)
        peaks = cv2.bitwise_and(cv2.compare(bpc, dil, cv2.CMP_GE), cv2.compare(bpc, float(threshold), cv2.CMP_GT))
        if self.mask255 is not None:
            if self.coarse_mask is None or self.coarse_mask.shape != bpc.shape:
                self.coarse_mask = cv2.resize(self.mask255, (bpc.shape[1], bpc.shape[0]),
                                              interpolation=cv2.INTER_NEAREST)
            peaks = cv2.bitwise_and(peaks, self.coarse_mask)
        found = cv2.findNonZero(peaks)
        if found is None:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        found = found.reshape(-1, 2).astype(np.int64)
        y0 = self.roi[0].start if self.roi is not None else 0
        x0 = self.roi[1].start if self.roi is not None else 0
        return 2 * found[:, 1] + y0, 2 * found[:, 0] + x0

    def bandpass(self, image: np.ndarray) -> np.ndarray:
        if self.roi is not None:
            image = image[self.roi]
        return _bandpass(image, self.p)

    def candidates(self, bp: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        dil = cv2.dilate(bp, self.kernel)
        peaks = cv2.compare(bp, dil, cv2.CMP_GE)
        above = cv2.compare(bp, float(threshold), cv2.CMP_GT)
        peaks = cv2.bitwise_and(peaks, above)
        if self.mask is not None:
            peaks = cv2.bitwise_and(peaks, self.mask255)
        found = cv2.findNonZero(peaks)
        if found is None:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        found = found.reshape(-1, 2)
        return found[:, 1].astype(np.int64), found[:, 0].astype(np.int64)

    def detect(self, image: np.ndarray, threshold: float | None = None,
               min_mass: float | None = None) -> tuple[np.ndarray, ...]:
        """Arrays x_px, y_px, mass, size, peak of the balls in one frame (full-frame pixel coordinates)."""
        p = self.p
        thr = p.threshold if threshold is None else threshold
        if self.coarse and p.coarse_threshold > 0:
            iy, ix = self.coarse_candidates(self.coarse_bandpass(image), p.coarse_threshold)
            if not len(iy):
                empty = np.empty(0)
                return empty, empty, empty, empty, empty
            patches = self.local.patches(image, iy, ix)
            x, y, mass, size, peak = self.refiner.refine_patches(patches, iy, ix)
            ok = peak > thr
            x, y, mass, size, peak = x[ok], y[ok], mass[ok], size[ok], peak[ok]
            offset = False
        else:
            bp = self.bandpass(image)
            ys, xs = self.candidates(bp, thr)
            if not len(ys):
                empty = np.empty(0)
                return empty, empty, empty, empty, empty
            x, y, mass, size, peak = self.refiner.refine(bp, ys, xs)
            offset = True
        keep = mass >= (p.min_mass if min_mass is None else min_mass)
        x, y, mass, size, peak = x[keep], y[keep], mass[keep], size[keep], peak[keep]
        if len(x) > 1:
            # Two maxima of one ball (a plateau or a flat top) refine to the same place: keep the heavier.
            from scipy.spatial import cKDTree

            pairs = cKDTree(np.column_stack([x, y])).query_pairs(0.5 * p.separation_px, output_type="ndarray")
            if len(pairs):
                drop = np.where(mass[pairs[:, 0]] >= mass[pairs[:, 1]], pairs[:, 1], pairs[:, 0])
                keep = np.ones(len(x), bool)
                keep[drop] = False
                x, y, mass, size, peak = x[keep], y[keep], mass[keep], size[keep], peak[keep]
        if offset and self.roi is not None:
            x = x + self.roi[1].start
            y = y + self.roi[0].start
        return x, y, mass, size, peak
