"""Calibration of the detection threshold and minimum mass on a few frames of a recording.

The band-pass noise level is estimated robustly over the plate; the local maxima well above it are split
into a dim population (texture, scratches, dust) and the bright balls, and the thresholds are set from the
balls' median peak and mass (see :func:`calibrate`).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from chladni_models.tracking.detection import DetectionParameters, _Detector

__all__ = ["calibrate"]

logger = logging.getLogger(__name__)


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
    """Learn how the balls look and set the detection thresholds from a few frames.

    Unless ``params.locate`` is ``centroid``, the balls' radial profiles, the smallest correlation with them
    and the thresholds are learnt by :func:`.geometry.learn_geometry` (the balls are then located by their
    geometry). Otherwise, or when too few balls are seen to learn a profile, the centroid's thresholds:

    The band-pass noise level ``sigma`` is estimated robustly over the plate. Local maxima above
    ``5 sigma`` are split into a dim population (surface texture, scratches, dust) and the bright balls
    (Otsu on the log of their peak values, kept only when the two groups are clearly apart); the threshold
    goes at 40% of the balls' median peak (at least ``6 sigma``) and the minimum mass at 30% of their median
    mass, which keeps motion-blurred balls while rejecting the texture.
    """
    p = params.resolved()
    if p.locate != "centroid":
        if p.geometry and p.threshold and p.min_mass:
            return p
        from chladni_models.tracking.geometry import learn_geometry

        learnt = learn_geometry(images, dataclasses.replace(p, profile=(), fine_profile=()), mask, roi,
                                _split_populations)
        if learnt.geometry:
            return learnt
        logger.info("too few balls to learn their profile from: located by their intensity centroid")
        p = dataclasses.replace(p, locate="centroid")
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
        return dataclasses.replace(p, threshold=p.threshold or 8 * noise, min_mass=p.min_mass or 1.0)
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
    return dataclasses.replace(p, threshold=p.threshold or max(6 * noise, 0.4 * ref_peak),
                               min_mass=p.min_mass or 0.3 * ref_mass, coarse_threshold=coarse)
