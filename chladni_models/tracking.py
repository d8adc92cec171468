"""Particle tracking: sub-pixel detection of the balls in every frame and linking them into tracks.

Detection follows trackpy's recipe (Crocker & Grier): a band-pass (Gaussian of ``noise_size`` minus a box
of 1.7 ball diameters) removes the uneven lighting, the texture and the sensor noise; local maxima above a
calibrated threshold are the candidates; each is refined to sub-pixel precision by an iterated,
intensity-weighted centroid in a circular mask. Unlike trackpy the mask is anti-aliased and re-centred on
the sub-pixel estimate, which removes most of the pixel-locking bias; balls of 7 px and more are first found
on a 2x-downsampled band-pass and the full-resolution band-pass is evaluated only in patches around them;
everything is vectorised over the balls of a frame. It is about 30 times faster than trackpy's numba
``locate`` at a lower RMS error (``benchmarks/track.py``).

Videos are linked by a nearest-neighbour linker with memory whose ambiguous subnetworks are solved by a
minimum-cost assignment (the tracks of trackpy's ``link``, about 8 times faster); the lab's before/after
image pairs by a predictive Hungarian assignment, as balls move up to a few mm between the two images.

The tracks table (see ``docs/recording-format.md``) has columns ``frame, particle, x_px, y_px, x_mm, y_mm,
mass, size, recording``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import InputError
from .fileio import provenance
from .recording import Recording, open_recording, px_to_mm

__all__ = [
    "TRACK_COLUMNS",
    "DetectionParameters",
    "detect_frame",
    "detect_frames",
    "detection_parameters",
    "link_pairs",
    "link_video",
    "track",
    "track_recording",
]

logger = logging.getLogger(__name__)

#: Columns of the tracks table, in order.
TRACK_COLUMNS = ["frame", "particle", "x_px", "y_px", "x_mm", "y_mm", "mass", "size", "recording"]
_DET_COLUMNS = ["frame", "x_px", "y_px", "mass", "size"]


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

    def resolved(self) -> DetectionParameters:
        """A copy with every automatic (0) size parameter filled in from the diameter."""
        d = self.diameter_px
        # A box of 1.7 diameters: wide enough to hold the ball, narrow enough to follow the texture and keep
        # neighbours out (measured: 0.045-0.05 px RMS against 0.06-0.08 px for trackpy's habitual 2-3 d).
        box = self.smoothing_size_px or max(2 * math.ceil(2 * self.noise_size_px) + 3, int(1.7 * d))
        box += 1 - box % 2
        return DetectionParameters(
            diameter_px=d, noise_size_px=self.noise_size_px, smoothing_size_px=box,
            mask_radius_px=self.mask_radius_px or (d / 2 + 1.5),
            separation_px=self.separation_px or max(2.0, 0.8 * d),
            threshold=self.threshold, min_mass=self.min_mass, dark=self.dark,
            refine_iterations=self.refine_iterations, coarse_threshold=self.coarse_threshold)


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
    return DetectionParameters(**{**asdict(base), **overrides}).resolved()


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


def detect_frame(image: np.ndarray, params: DetectionParameters) -> pd.DataFrame:
    """Detect the balls in one grayscale frame.

    Parameters
    ----------
    image : array (height, width)
        8-bit (or float) grayscale frame.
    params : DetectionParameters
        With ``threshold`` and ``min_mass`` set (see :func:`calibrate`).

    Returns
    -------
    DataFrame
        Columns ``x_px, y_px, mass, size`` (size: radius of gyration, px).
    """
    x, y, mass, size, _ = _Detector(params.resolved()).detect(image)
    return pd.DataFrame({"x_px": x, "y_px": y, "mass": mass, "size": size})


def _split_populations(values: np.ndarray) -> float | None:
    """Otsu split of ``log(values)`` into a dim population (texture, dust) and a bright one (balls).

    Returns the split value, or None when the values do not form two clearly separate groups (the medians
    of the two sides less than 2.5 times apart): then every value belongs to the balls.
    """
    v = np.log(values[values > 0])
    if v.size < 4:
        return None
    order = np.sort(v)
    n = order.size
    csum = np.cumsum(order)
    k = np.arange(1, n)
    w0, w1 = k / n, 1 - k / n
    m0 = csum[:-1] / k
    m1 = (csum[-1] - csum[:-1]) / (n - k)
    best = int(np.argmax(w0 * w1 * (m0 - m1) ** 2))
    low, high = order[: best + 1], order[best + 1:]
    if np.exp(np.median(high) - np.median(low)) < 2.5:
        return None
    return float(np.exp((order[best] + order[best + 1]) / 2))


def calibrate(images: list[np.ndarray], params: DetectionParameters, mask: np.ndarray | None = None,
              roi: tuple[slice, slice] | None = None) -> DetectionParameters:
    """Set the detection threshold and minimum mass from a few frames.

    The band-pass noise level ``sigma`` is estimated robustly over the plate. Local maxima above
    ``5 sigma`` are split into a dim population (surface texture, scratches, dust) and the bright balls
    (Otsu on the log of their peak values, kept only when the two groups are clearly apart); the threshold
    goes at 40% of the balls' median peak (at least ``6 sigma``) and the minimum mass at 30% of their median
    mass, which keeps motion-blurred balls while rejecting the texture.
    """
    p = params.resolved()
    det = _Detector(p, mask, roi)
    peaks, masses, noises, positions = [], [], [], []
    for image in images:
        bp = det.bandpass(image)
        region = bp[mask.astype(bool)] if mask is not None else bp.ravel()
        sample = region[:: max(1, region.size // 200_000)]
        # bp is clipped at 0, so its noise is read from the upper half of the background's distribution.
        noises.append(float(np.percentile(sample, 75)) / 0.6745 + 1e-3)
        ys, xs = det.candidates(bp, 5 * noises[-1])
        if len(ys):
            x, y, mass, _, peak = det.refiner.refine(bp, ys, xs)
            peaks.append(peak)
            masses.append(mass)
            positions.append((x, y, peak))
        else:
            positions.append((np.empty(0), np.empty(0), np.empty(0)))
    noise = float(np.median(noises)) if noises else 1.0
    if not peaks or sum(len(v) for v in peaks) == 0:
        return DetectionParameters(**{**asdict(p), "threshold": p.threshold or 8 * noise,
                                      "min_mass": p.min_mass or 1.0})
    peak = np.concatenate(peaks)
    mass = np.concatenate(masses)
    split = _split_populations(peak)
    balls = peak > split if split is not None else np.ones(peak.size, bool)
    ref_peak = float(np.median(peak[balls]))
    ref_mass = float(np.median(mass[balls]))
    coarse = p.coarse_threshold
    if det.coarse and not coarse:
        # The balls' peaks on the downsampled band-pass (max over the 3x3 coarse pixels around each ball).
        values = []
        for image, (x, y, pk) in zip(images, positions, strict=True):
            bpc = det.coarse_bandpass(image)
            sel = pk > split if split is not None else np.ones(pk.size, bool)
            yc = np.clip(np.round(y[sel] / 2).astype(int), 1, bpc.shape[0] - 2)
            xc = np.clip(np.round(x[sel] / 2).astype(int), 1, bpc.shape[1] - 2)
            values.append(np.max([bpc[yc + a, xc + b] for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0))
        values = np.concatenate(values)
        coarse = 0.3 * float(np.median(values)) if values.size else 0.0
    logger.debug("calibration: noise %.2f, %d candidates, split %s, ball peak %.1f, mass %.0f", noise, peak.size,
                 split, ref_peak, ref_mass)
    return DetectionParameters(**{**asdict(p), "threshold": p.threshold or max(6 * noise, 0.4 * ref_peak),
                                  "min_mass": p.min_mass or 0.3 * ref_mass, "coarse_threshold": coarse})


def _detect_chunk(args: tuple) -> tuple[pd.DataFrame, list[int], list[int]]:
    """Worker: detect the balls in frames ``start .. stop - 1`` of a recording (runs in a subprocess)."""
    recording, p, start, stop = args
    mask, roi = _plate_mask(recording, p)
    det = _Detector(p, mask, roi)
    parts = []
    damaged = []
    for k, image in recording.frames.iter_frames(start, stop):
        if image is None:
            damaged.append(k)
            continue
        x, y, mass, size, _ = det.detect(image)
        parts.append((k, x, y, mass, size))
    if parts:
        n = np.array([len(v[1]) for v in parts])
        frame = pd.DataFrame({
            "frame": np.repeat(np.array([v[0] for v in parts], np.int64), n),
            "x_px": np.concatenate([v[1] for v in parts]), "y_px": np.concatenate([v[2] for v in parts]),
            "mass": np.concatenate([v[3] for v in parts]), "size": np.concatenate([v[4] for v in parts])})
        empty = [v[0] for v in parts if len(v[1]) == 0]
    else:
        frame = pd.DataFrame({c: np.empty(0, np.int64 if c == "frame" else float) for c in _DET_COLUMNS})
        empty = []
    return frame, sorted(damaged), empty


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)


def detect_frames(recording: Recording, params: DetectionParameters, *, frames: list[int] | None = None,
                  jobs: int = 1, progress: bool = True) -> tuple[pd.DataFrame, list[int], list[int]]:
    """Detect the balls in every frame of a recording (or the listed frames), in parallel chunks.

    Returns
    -------
    detections : DataFrame
        ``frame, x_px, y_px, mass, size``.
    damaged : list of int
        Frames that could not be decoded.
    empty : list of int
        Frames without any ball.
    """
    from tqdm import tqdm

    n = recording.frames.n_frames
    ranges: list[tuple[int, int]]
    if frames is not None:
        ranges = [(k, k + 1) for k in frames]
    else:
        chunk = max(64, min(1000, math.ceil(n / max(1, 4 * jobs))))
        ranges = [(a, min(n, a + chunk)) for a in range(0, n, chunk)]
    tasks = [(recording, params, a, b) for a, b in ranges]
    results = []
    bar = tqdm(total=sum(b - a for a, b in ranges), desc=f"track {recording.name}", unit="frame",
               disable=not progress, leave=False)
    if jobs > 1 and len(tasks) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # Not fork: OpenCV's thread pool in this process would deadlock the children. The fork server
        # imports this module once and forks the workers from that clean process.
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["chladni_models.tracking"])
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx,
                                 initializer=_worker_init) as pool:
            for (a, b), res in zip(ranges, pool.map(_detect_chunk, tasks), strict=True):
                results.append(res)
                bar.update(b - a)
    else:
        for (a, b), task in zip(ranges, tasks, strict=True):
            results.append(_detect_chunk(task))
            bar.update(b - a)
    bar.close()
    det = pd.concat([r[0] for r in results], ignore_index=True)
    damaged = sorted(k for r in results for k in r[1])
    empty = sorted(k for r in results for k in r[2])
    return det, damaged, empty


def link_video(detections: pd.DataFrame, search_range_px: float, memory: int = 3) -> pd.DataFrame:
    """Link detections across frames into tracks; adds ``particle``.

    Frame by frame, each detection joins the track whose last position is nearest within
    ``search_range_px``; tracks unseen for up to ``memory`` frames stay candidates at their last position.
    Where a detection has several candidate tracks or a track several candidate detections, that
    subnetwork is solved by a minimum total squared distance assignment (as trackpy's linker does), so
    the result is trackpy's for balls that stay apart, at a fraction of the cost.
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import cKDTree

    out = detections.sort_values("frame", kind="stable").reset_index(drop=True)
    n = len(out)
    particle = np.full(n, -1, np.int64)
    if n == 0:
        out["particle"] = particle
        return out
    frames = out["frame"].to_numpy()
    xy = out[["x_px", "y_px"]].to_numpy(float)
    bounds = np.flatnonzero(np.diff(frames)) + 1
    starts = np.concatenate([[0], bounds])
    stops = np.concatenate([bounds, [n]])
    pos = np.empty((0, 2))
    ids = np.empty(0, np.int64)
    last = np.empty(0, np.int64)
    next_id = 0
    big = 1e18
    for a, b in zip(starts, stops, strict=True):
        f = int(frames[a])
        pts = xy[a:b]
        keep = last >= f - 1 - memory
        pos, ids, last = pos[keep], ids[keep], last[keep]
        assign = np.full(b - a, -1, np.int64)  # index into the active tracks
        if len(pos):
            tree = cKDTree(pos)
            k = 2 if len(pos) > 1 else 1
            d, j = tree.query(pts, k=k, distance_upper_bound=search_range_px)
            d = d.reshape(len(pts), k)
            j = j.reshape(len(pts), k)
            has = np.isfinite(d[:, 0])
            ambiguous = np.isfinite(d[:, 1]) if k > 1 else np.zeros(len(pts), bool)
            claimed = np.bincount(j[has, 0], minlength=len(pos))
            simple = has & ~ambiguous & (claimed[np.minimum(j[:, 0], len(pos) - 1)] == 1)
            assign[simple] = j[simple, 0]
            hard = np.flatnonzero(has & ~simple)
            if len(hard):
                cand = tree.query_ball_point(pts[hard], search_range_px)
                tracks = np.unique(np.concatenate([np.asarray(c, np.int64) for c in cand]))
                tracks = tracks[~np.isin(tracks, assign[simple])]
                if len(tracks):
                    cost = ((pts[hard][:, None, :] - pos[tracks][None, :, :]) ** 2).sum(-1)
                    cost = np.where(cost <= search_range_px**2, cost, big)
                    r, c = linear_sum_assignment(cost)
                    ok = cost[r, c] < big
                    assign[hard[r[ok]]] = tracks[c[ok]]
        matched = assign >= 0
        new = np.flatnonzero(~matched)
        particle[a:b][matched] = ids[assign[matched]]
        pos[assign[matched]] = pts[matched]
        last[assign[matched]] = f
        new_ids = np.arange(next_id, next_id + len(new))
        next_id += len(new)
        particle[a:b][new] = new_ids
        pos = np.vstack([pos, pts[new]])
        ids = np.concatenate([ids, new_ids])
        last = np.concatenate([last, np.full(len(new), f, np.int64)])
    out["particle"] = particle
    return out


def link_pairs(detections: pd.DataFrame, max_step_px: float, neighbours: int = 6) -> pd.DataFrame:
    """Match the balls of each before/after image pair (frames ``2k`` and ``2k + 1``); adds ``particle``.

    A first Hungarian assignment on squared distances (pairs further than ``max_step_px`` apart are not
    matched) gives the local motion; each ball's expected position after the play is then its position plus
    the median motion of its ``neighbours`` nearest matched neighbours, and the assignment is repeated on the
    distances to the expected positions, which resolves most crossings where balls move far.
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import cKDTree

    out = detections.copy()
    out["particle"] = -1
    next_id = 0
    frames = out["frame"].to_numpy()
    big = 1e12
    for k in np.unique(frames // 2):
        ia = np.flatnonzero(frames == 2 * k)
        ib = np.flatnonzero(frames == 2 * k + 1)
        a = out[["x_px", "y_px"]].to_numpy()[ia]
        b = out[["x_px", "y_px"]].to_numpy()[ib]
        match_a = np.empty(0, np.int64)
        match_b = np.empty(0, np.int64)
        if len(a) and len(b):
            pred = a.copy()
            for it in range(2):
                d2 = ((pred[:, None, :] - b[None, :, :]) ** 2).sum(-1)
                limit = max_step_px**2 if it == 0 else (max_step_px / 2) ** 2
                cost = np.where(d2 <= limit, d2, big)
                ra, rb = linear_sum_assignment(cost)
                good = cost[ra, rb] < big
                match_a, match_b = ra[good], rb[good]
                if len(match_a) < 3:
                    break
                motion = b[match_b] - a[match_a]
                tree = cKDTree(a[match_a])
                nn = min(neighbours + 1, len(match_a))
                _, idx = tree.query(a, k=nn)
                idx = np.asarray(idx).reshape(len(a), nn)
                # Leave each ball's own match out of its prediction.
                local = np.median(motion[idx[:, 1:]] if nn > 1 else motion[idx], axis=1)
                pred = a + local
        ids_a = np.arange(next_id, next_id + len(ia))
        next_id += len(ia)
        ids_b = np.empty(len(ib), np.int64)
        ids_b[:] = -1
        ids_b[match_b] = ids_a[match_a]
        unmatched = ids_b < 0
        ids_b[unmatched] = np.arange(next_id, next_id + int(unmatched.sum()))
        next_id += int(unmatched.sum())
        out.iloc[ia, out.columns.get_loc("particle")] = ids_a
        out.iloc[ib, out.columns.get_loc("particle")] = ids_b
    out["particle"] = out["particle"].astype(np.int64)
    return out


def track(recording: Recording, *, jobs: int = 1, progress: bool = True,
          search_range_mm: float | None = None, max_step_mm: float = 4.0,
          detection: DetectionParameters | None = None) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Detect and link the balls of an opened recording.

    Parameters
    ----------
    recording : Recording
        From :func:`chladni_models.recording.open_recording`.
    jobs : int
        Worker processes for detection (frame chunks are spread over them).
    progress : bool
        Progress bar on stderr.
    search_range_mm : float, optional
        Largest motion of a ball between two consecutive video frames; default: 0.6 diameters.
    max_step_mm : float
        Largest motion of a ball during one play (image pairs only).
    detection : DetectionParameters, optional
        Override the automatic detection parameters.

    Returns
    -------
    tracks : DataFrame
        Columns :data:`TRACK_COLUMNS`, sorted by frame then particle.
    metadata : dict
        ``table, plate, recording, detection, linking, damaged_frames, empty_frames, counts, provenance``.

    Raises
    ------
    InputError
        For a truncated video (its last frames do not decode) or a recording in which no ball is found.
    """
    p = detection.resolved() if detection is not None else detection_parameters(recording)
    mask, roi = _plate_mask(recording, p)
    # Calibrate on a few frames spread over the recording (the first one that decodes at least).
    n = recording.frames.n_frames
    probe_frames = sorted({0, n // 3, (2 * n) // 3, n - 1}) if recording.layout == "video" \
        else list(range(0, min(n, 6), 1))
    images = [img for _, img in ((k, next(iter(recording.frames.iter_frames(k, k + 1)))[1]) for k in probe_frames)
              if img is not None]
    if not images:
        raise InputError(recording.frames.path, "unreadable frames (none of the probed frames decodes)")
    if detection is None or not (detection.threshold and detection.min_mass):
        p = calibrate(images, p, mask, roi)
    det, damaged, empty = detect_frames(recording, p, jobs=jobs, progress=progress)
    if damaged:
        tail = 0
        while tail < len(damaged) and damaged[-1 - tail] == n - 1 - tail:
            tail += 1
        last_needed = int(recording.plays["end_frame"].max()) if len(recording.plays) else -1
        if tail and recording.frames.kind == "video" and (tail > 2 or n - tail <= last_needed):
            # A container may over-state its frame count by a frame or two; more, or plays reaching into the
            # frames that do not decode, is a truncated file.
            raise InputError(recording.frames.path, f"truncated video: the container declares {n} frames but "
                                                    f"the last {tail} do not decode (plays need frames up to "
                                                    f"{last_needed})")
        logger.warning("%s: %d damaged frame(s) skipped: %s", recording.name, len(damaged),
                       _frame_list(damaged))
    if det.empty:
        raise InputError(recording.frames.path, "no particles found in any frame (check particle_diameter_mm, "
                                                "particle_polarity and the plate corners)")
    if empty:
        logger.warning("%s: %d frame(s) without any particle skipped: %s", recording.name, len(empty),
                       _frame_list(empty))
    if recording.layout == "pairs":
        linked = link_pairs(det, max_step_mm * recording.px_per_mm)
        linking = {"method": "predictive Hungarian per image pair", "max_step_mm": max_step_mm}
    else:
        sr_mm = search_range_mm if search_range_mm is not None else 0.6 * recording.particle_diameter_mm
        linked = link_video(det, sr_mm * recording.px_per_mm)
        linking = {"method": "nearest neighbour with subnetwork assignment", "search_range_mm": sr_mm,
                   "memory": 3}
    xy_mm = px_to_mm(recording.h_px_to_mm, linked[["x_px", "y_px"]].to_numpy())
    tracks = pd.DataFrame({
        "frame": linked["frame"].to_numpy(np.int64), "particle": linked["particle"].to_numpy(np.int64),
        "x_px": linked["x_px"].to_numpy(float), "y_px": linked["y_px"].to_numpy(float),
        "x_mm": xy_mm[:, 0], "y_mm": xy_mm[:, 1], "mass": linked["mass"].to_numpy(float),
        "size": linked["size"].to_numpy(float)})
    tracks["recording"] = recording.name
    tracks = tracks.sort_values(["frame", "particle"], kind="stable").reset_index(drop=True)
    counts = {"frames": int(n), "detections": len(tracks), "particles": int(tracks["particle"].nunique()),
              "damaged_frames": len(damaged), "empty_frames": len(empty),
              "median_per_frame": float(tracks.groupby("frame").size().median())}
    width, height = recording.plate_size_mm
    metadata = {
        "table": "tracks",
        "plate": {"width_mm": width, "height_mm": height},
        "recording": recording.metadata(),
        "detection": {k: (float(v) if isinstance(v, float | int) and not isinstance(v, bool) else v)
                      for k, v in asdict(p).items()},
        "linking": linking,
        "damaged_frames": damaged,
        "empty_frames": empty,
        "counts": counts,
    }
    return tracks, metadata


def _frame_list(frames: list[int], limit: int = 20) -> str:
    text = ", ".join(str(k) for k in frames[:limit])
    return text + (f" ... ({len(frames) - limit} more)" if len(frames) > limit else "")


def track_recording(recording_dir: str | os.PathLike[str], *, jobs: int = 1,
                    progress: bool = True) -> tuple[pd.DataFrame, dict]:
    """Track the balls of a recording folder: sub-pixel detection in every frame, then linking.

    Parameters
    ----------
    recording_dir : path-like
        A recording folder (video or image pairs layout, see ``docs/recording-format.md``).
    jobs : int
        Worker processes for detection.
    progress : bool
        Progress bar on stderr.

    Returns
    -------
    tracks : DataFrame
        The tracks table: ``frame, particle, x_px, y_px, x_mm, y_mm, mass, size, recording``.
    metadata : dict
        ``{"table": "tracks", "plate": {"width_mm", "height_mm"}, "recording": {...}, "detection",
        "linking", "damaged_frames", "empty_frames", "counts", "provenance"}``.

    Raises
    ------
    InputError
        For a recording that cannot be read or is inconsistent.
    """
    recording = open_recording(recording_dir)
    tracks, metadata = track(recording, jobs=jobs, progress=progress)
    metadata["provenance"] = provenance("chladni_models.tracking.track_recording",
                                        {"recording_dir": str(recording_dir), "jobs": jobs,
                                         "detection": metadata["detection"], "linking": metadata["linking"]},
                                        sources=[*recording.sources, *_frame_sources(recording)])
    return tracks, metadata


def _frame_sources(recording: Recording) -> list[Path]:
    """The video file (image sequences and pairs are too many files to hash; their folder is recorded)."""
    return [recording.frames.path] if recording.frames.kind == "video" else []
