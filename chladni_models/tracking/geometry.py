"""Detection by geometry: one candidate per ball, located by fitting its learnt profile (see :mod:`.rings`).

The plate's background is removed by a grey opening over 1.5 diameters (it reads the dark gaps between the
balls of a cluster, where a local mean would read their light). Candidates are the maxima of a matched filter,
the learnt ring (dark centre, bright crest) made zero-mean over the ball's disc: it peaks once at a ring's
centre, twice for two touching balls, and responds to a shadowed ball's own contrast inside a cluster. Each
candidate is located from the filter's sub-pixel peak (within a few tenths of a pixel of the centre) by fitting
the profile of the nearly unsmoothed image (smoothing mixes a ring's uneven brightness into its shape and would
bias the centre); the profile of the image smoothed by ``noise_size_px``, which converges from a pixel away,
serves the calibration, whose balls start from a blurred map. A candidate is a ball when its rays carry the
profile with a median amplitude of at least ``min_amplitude`` (a dust speck lights one or two rays), its image
correlates with the profile (``min_score``), its edge radius is near the profile's (``radius_tolerance_px``) and
its mass passes ``min_mass``; these thresholds are fractions of the balls' own medians, learnt by
:func:`learn_geometry`. Before a profile is learnt, a Gaussian blur of a quarter diameter, which fills a ring's dark
centre, stands in for the matched filter.

Classes and functions
---------------------
GeometryDetector
    The frame detector (``detect(image)`` as :class:`.detection._Detector`).
learn_geometry
    The calibration of the profiles and thresholds from a few frames.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from chladni_models.tracking.detection import DetectionParameters, _Detector
from chladni_models.tracking.rings import RingRefiner, blob_sigma, learn_profile, profile_shape

__all__ = []

logger = logging.getLogger(__name__)

#: Gaussian smoothing of the final fit, px: just enough to make bilinear sampling of the image smooth.
FINE_NOISE_PX = 0.35


class _Frame:
    """One frame prepared for detection: the plate region flattened (its background removed) and smoothed."""

    def __init__(self, shape: tuple[int, ...], origin: tuple[int, int], smooth: np.ndarray | None,
                 fine: np.ndarray) -> None:
        self.shape = shape
        self.origin = origin
        self.smooth_roi = smooth
        self.fine_roi = fine

    def patches(self, which: str, iy: np.ndarray, ix: np.ndarray, half: int) -> np.ndarray:
        """Patches (n, 2 half + 1, 2 half + 1) of ``smooth`` or ``fine`` about full-frame pixels ``(iy, ix)``
        (the edge pixels repeated beyond the plate region)."""
        src = self.smooth_roi if which == "smooth" else self.fine_roi
        k = np.arange(-half, half + 1)
        y = np.clip(iy[:, None] - self.origin[0] + k[None, :], 0, src.shape[0] - 1)
        x = np.clip(ix[:, None] - self.origin[1] + k[None, :], 0, src.shape[1] - 1)
        return src[y[:, :, None], x[:, None, :]]


class GeometryDetector:
    """Candidates by a matched filter, located by the learnt profile (vectorised over a frame's balls).

    The plate's background is removed by a grey opening (a minimum then a maximum over 1.5 diameters), not by
    a local mean: inside a dense cluster the local mean is the neighbours' light, which would bury the dim,
    shadowed balls, while the opening reads the dark gaps between them.

    Parameters
    ----------
    p : DetectionParameters
        Resolved, with the profiles learnt (unless ``learning``).
    mask, roi
        The plate mask and its bounding box (:func:`.detection._plate_mask`), or None for the whole frame.
    learning : bool
        Only the candidate map (a Gaussian blur) for :func:`learn_geometry`, before a profile exists.
    """

    def __init__(self, p: DetectionParameters, mask: np.ndarray | None = None,
                 roi: tuple[slice, slice] | None = None, *, learning: bool = False) -> None:
        import cv2

        self.p = p
        self.base = _Detector(p, mask, roi)
        d = p.diameter_px
        self.coarse = d >= 7.0
        self.sigma = blob_sigma(d)
        # Touching balls are one diameter apart, a ring's side lobes in the matched filter up to about 0.7
        # diameters from its centre: a maximum is a candidate when it is the largest within 0.7 diameters.
        self.suppress_px = 0.7 * d
        self.kernel3 = np.ones((3, 3), np.uint8)
        self.bg_factor = 2 if self.coarse else 1
        k = math.ceil(1.5 * d / self.bg_factor)
        k += 1 - k % 2
        self.bg_kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
        self.bg_box = k
        self.mask_small = None
        self.template = None
        self.learning = learning
        #: Sub-pixel offsets (x, y) of the last candidates from their integer pixels, px.
        self.start: tuple[np.ndarray, np.ndarray] = (np.empty(0), np.empty(0))
        if learning:
            return
        # One fit from the matched filter's peak: a first fit of the smoothed profile (which converges from a pixel
        # away) before it would double the cost and hardly change the error. A ball leaves the iterations once its
        # centre moves less than 0.01 px; a finer tolerance only adds iterations (both measured in
        # docs/recording-format.md, "Ring-imaged balls").
        self.refiner = RingRefiner(np.asarray(p.fine_profile), d, iterations=4, tolerance_px=0.01)
        self.edge_px = float(self.refiner.shape["edge_px"])
        self.tolerance_px = p.radius_tolerance_px or max(0.6, 0.3 * self.edge_px)
        # The matched filter: the fine profile (a ring's dark centre and its bright crest), zero-mean over the
        # ball's disc and half a pixel beyond, at full resolution. Its response peaks sharply at a ball's centre,
        # so touching balls give two peaks and a ring one, and it reads a ring's own contrast, which a shadowed
        # ball keeps inside a cluster. At full resolution: on the 2x-downsampled image a dense cluster loses balls
        # (docs/recording-format.md, "Ring-imaged balls").
        reach = self.refiner.shape["edge_px"] + 0.5
        m = math.ceil(reach)
        k = np.arange(-m, m + 1, dtype=float)
        r = np.hypot(k[None, :], k[:, None])
        inside = r <= reach
        template = np.interp(r, self.refiner.radii, self.refiner.profile)
        template = np.where(inside, template - template[inside].mean(), 0.0)
        self.template = (template / np.abs(template).sum()).astype(np.float32)

    def prepare(self, image: np.ndarray) -> _Frame:
        """The plate region of a frame without its background, nearly unsmoothed for the fit (and smoothed by
        ``noise_size_px`` for the calibration's blurred map and first fits)."""
        import cv2

        roi = self.base.roi
        sub = image[roi] if roi is not None else image
        f = self.bg_factor
        if sub.dtype == np.uint8 and f == 1:
            # 8-bit frames: the grey opening of the integers is exact in 8 bits and faster there than in float; the
            # mean over the box is taken in float.
            sub8 = cv2.bitwise_not(sub) if self.p.dark else sub
            sub = sub8.astype(np.float32)
            small = sub8
        else:
            sub = sub.astype(np.float32)
            if self.p.dark:
                sub = 255.0 - sub
            small = sub
        h, w = sub.shape
        if f > 1:
            small = cv2.resize(sub, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
        bg = cv2.dilate(cv2.erode(small, self.bg_kernel, borderType=cv2.BORDER_REPLICATE), self.bg_kernel,
                        borderType=cv2.BORDER_REPLICATE)
        bg = cv2.boxFilter(bg, cv2.CV_32F, (self.bg_box, self.bg_box), borderType=cv2.BORDER_REPLICATE)
        if f > 1:
            bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
        flat = cv2.subtract(sub, bg)
        smooth = cv2.GaussianBlur(flat, (0, 0), self.p.noise_size_px) if self.learning else None
        fine = cv2.GaussianBlur(flat, (0, 0), FINE_NOISE_PX)
        origin = (roi[0].start, roi[1].start) if roi is not None else (0, 0)
        return _Frame(image.shape, origin, smooth, fine)

    def blob_map(self, frame: _Frame) -> tuple[np.ndarray, int]:
        """The candidate map of the plate region (matched filter, or a Gaussian blur before a profile is learnt)
        and its scale (1, or 2 when downsampled)."""
        import cv2

        if self.template is not None:
            return cv2.filter2D(frame.fine_roi, cv2.CV_32F, self.template, borderType=cv2.BORDER_REFLECT), 1
        bp = frame.smooth_roi
        scale = 2 if self.coarse else 1
        if scale > 1:
            h, w = bp.shape
            bp = cv2.resize(bp[: h - h % 2, : w - w % 2], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        return cv2.GaussianBlur(bp, (0, 0), self.sigma / scale), scale

    def plate(self, blob: np.ndarray) -> np.ndarray | None:
        """The plate mask (0/255) at the scale of a blob map, or None without a mask."""
        import cv2

        mask = self.base.mask255
        if mask is None or mask.shape == blob.shape:
            return mask
        if self.mask_small is None or self.mask_small.shape != blob.shape:
            self.mask_small = cv2.resize(mask, (blob.shape[1], blob.shape[0]), interpolation=cv2.INTER_NEAREST)
        return self.mask_small

    def candidates(self, frame: _Frame, blob: np.ndarray, scale: int, threshold: float) -> tuple[np.ndarray, ...]:
        """Full-frame integer positions ``iy, ix`` and map values of the local maxima above threshold."""
        import cv2

        # Local maxima of 3 x 3 first (cheap), then of the suppression radius among those few.
        dil = cv2.dilate(blob, self.kernel3)
        peaks = cv2.bitwise_and(cv2.compare(blob, dil, cv2.CMP_GE), cv2.compare(blob, float(threshold), cv2.CMP_GT))
        mask = self.plate(blob)
        if mask is not None:
            peaks = cv2.bitwise_and(peaks, mask)
        found = cv2.findNonZero(peaks)
        if found is None:
            self.start = (np.empty(0), np.empty(0))
            return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0)
        found = found.reshape(-1, 2).astype(np.int64)
        fy, fx = found[:, 1], found[:, 0]
        value = blob[fy, fx]
        keep = _suppress(fx, fy, value, self.suppress_px / scale)
        fy, fx, value = fy[keep], fx[keep], value[keep]
        # Sub-pixel peak of the blob (a parabola through three values on each axis): the fit's starting point.
        h, w = blob.shape
        left, right = blob[fy, np.maximum(fx - 1, 0)], blob[fy, np.minimum(fx + 1, w - 1)]
        up, down = blob[np.maximum(fy - 1, 0), fx], blob[np.minimum(fy + 1, h - 1), fx]
        with np.errstate(invalid="ignore", divide="ignore"):
            ox = np.nan_to_num(0.5 * (left - right) / (left - 2 * value + right))
            oy = np.nan_to_num(0.5 * (up - down) / (up - 2 * value + down))
        roi = self.base.roi
        y0 = roi[0].start if roi is not None else 0
        x0 = roi[1].start if roi is not None else 0
        sub_x = scale * (fx + np.clip(ox, -0.5, 0.5)) + x0
        sub_y = scale * (fy + np.clip(oy, -0.5, 0.5)) + y0
        iy = np.clip(np.round(sub_y).astype(np.int64), 0, frame.shape[0] - 1)
        ix = np.clip(np.round(sub_x).astype(np.int64), 0, frame.shape[1] - 1)
        self.start = (sub_x - ix, sub_y - iy)
        return iy, ix, value

    def locate(self, frame: _Frame, iy: np.ndarray, ix: np.ndarray,
               start: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """The fit for candidates at integer ``(iy, ix)`` (from sub-pixel offsets ``start``, px); adds ``mass``
        and ``size``."""
        patches = frame.patches("fine", iy, ix, self.refiner.big_half)
        o = self.refiner.refine_patches(patches, *(start if start is not None else (None, None)))
        o["mass"], o["size"] = _mass_size(patches, o["dx"], o["dy"], self.edge_px + 1.0)
        return o

    def detect(self, image: np.ndarray, threshold: float | None = None,
               min_mass: float | None = None) -> tuple[np.ndarray, ...]:
        """Arrays x_px, y_px, mass, size, peak of the balls in one frame (full-frame pixel coordinates)."""
        p = self.p
        frame = self.prepare(image)
        blob, scale = self.blob_map(frame)
        iy, ix, peak = self.candidates(frame, blob, scale, p.threshold if threshold is None else threshold)
        empty = np.empty(0)
        if not len(iy):
            return empty, empty, empty, empty, empty
        o = self.locate(frame, iy, ix, self.start)
        # Rays: a ball's fit uses nearly all of its rays, a shadowed one in a cluster fewer, and a candidate beside a
        # touching pair, fitted to parts of both rings, under half of them: hence the bound of 0.45 (the shares
        # measured: docs/recording-format.md, "Ring-imaged balls").
        keep = ((o["score"] >= p.min_score) & (np.abs(o["radius"] - self.edge_px) <= self.tolerance_px)
                & (o["rays"] >= 0.45) & (o["amplitude"] >= p.min_amplitude)
                & (o["mass"] >= (p.min_mass if min_mass is None else min_mass)))
        x, y = ix[keep] + o["dx"][keep], iy[keep] + o["dy"][keep]
        mass, size, peak, score = o["mass"][keep], o["size"][keep], peak[keep], o["score"][keep]
        if len(x) > 1:
            # Two balls' centres are a diameter apart at least. Much closer ones are two candidates of one ball, or
            # a candidate beside a touching pair or inside a cluster fitted to parts of its neighbours: from the
            # best fit down, each is kept unless a kept one lies within 0.6 diameters (greedy, so a dropped
            # candidate drops nothing). Not closer to a diameter: a recording's stated diameter may be too large
            # (as the shared footage's is: docs/recording-format.md, "Ring-imaged balls").
            ok = _suppress(x, y, score, 0.6 * p.diameter_px)
            x, y, mass, size, peak = x[ok], y[ok], mass[ok], size[ok], peak[ok]
        return x, y, mass, size, peak


def _suppress(x: np.ndarray, y: np.ndarray, value: np.ndarray, radius: float) -> np.ndarray:
    """Greedy non-maximum suppression: mask of the points kept, from the largest down, each one kept unless a kept
    point lies within ``radius``. A bright ball's side lobe is dropped by the ball and then no longer drops a
    dim neighbour beyond it, as a maximum filter of that radius would."""
    from scipy.spatial import cKDTree

    keep = np.ones(len(x), bool)
    if len(x) < 2:
        return keep
    tree = cKDTree(np.column_stack([x, y]).astype(float))
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if not len(pairs):
        return keep
    rank = np.empty(len(x), np.int64)
    rank[np.argsort(-value, kind="stable")] = np.arange(len(x))
    # The greedy pass in rounds over all pairs at once: a point all of whose larger neighbours are settled is
    # kept unless one of them was kept. Each round settles at least the largest unsettled point; chains of
    # side lobes are a few points long, so it takes a few rounds (faster than a loop over the pairs:
    # docs/recording-format.md, "Ring-imaged balls").
    a, b = pairs[:, 0], pairs[:, 1]
    hi = np.where(rank[a] < rank[b], a, b)
    lo = np.where(rank[a] < rank[b], b, a)
    state = np.zeros(len(x), np.int8)  # 0 unsettled, 1 kept, -1 dropped
    while True:
        unsettled = state == 0
        if not unsettled.any():
            break
        blocked = np.zeros(len(x), bool)
        blocked[lo[state[hi] == 1]] = True
        waiting = np.zeros(len(x), bool)
        waiting[lo[state[hi] == 0]] = True
        state[unsettled & blocked] = -1
        state[unsettled & ~blocked & ~waiting] = 1
    return state == 1


def _mass_size(patches: np.ndarray, cx: np.ndarray, cy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Integrated band-pass in an anti-aliased disc of ``radius`` about each centre, and its radius of gyration.

    The flattened frame dips below zero where the smoothed background overshoots a dark gap; those pixels hold
    no light of a ball and count as zero (as the centroid's band-pass is clipped at zero), so the mass is never
    negative and the radius of gyration is a real number even for a candidate on an empty gap.
    """
    patches = np.maximum(patches, 0.0)
    side = patches.shape[1]
    k = np.arange(side, dtype=np.float32) - side // 2
    dx = k[None, None, :] - cx[:, None, None].astype(np.float32)
    dy = k[None, :, None] - cy[:, None, None].astype(np.float32)
    r2 = dx * dx + dy * dy
    w = patches * np.clip(radius + 0.5 - np.sqrt(r2), 0.0, 1.0)
    tot = w.sum(axis=(1, 2)) + 1e-12
    return tot, np.sqrt((w * r2).sum(axis=(1, 2)) / tot)


def _isolated(x: np.ndarray, y: np.ndarray, distance: float) -> np.ndarray:
    """Points with no other point within ``distance``."""
    from scipy.spatial import cKDTree

    if len(x) < 2:
        return np.ones(len(x), bool)
    d, _ = cKDTree(np.column_stack([x, y])).query(np.column_stack([x, y]), k=2)
    return d[:, 1] > distance


def _candidates(det: GeometryDetector, frames: list[_Frame], k_sigma: float,
                maps: list[tuple[np.ndarray, int]] | None = None, floor: float = 0.0) -> tuple[list[tuple], float]:
    """Candidates above ``k_sigma`` times the blob map's noise (and above ``floor``) in each prepared frame, and
    that noise (median); ``maps`` are the frames' blob maps when already computed."""
    found = []
    noises = []
    for k, frame in enumerate(frames):
        blob, scale = maps[k] if maps is not None else det.blob_map(frame)
        plate = det.plate(blob)
        region = blob[plate.astype(bool)] if plate is not None else blob.ravel()
        sample = np.abs(region[:: max(1, region.size // 50_000)])
        # The map is clipped or signed: its noise is read from the median absolute value of the background.
        noises.append(float(np.median(sample)) / 0.6745 + 1e-6)
        iy, ix, value = det.candidates(frame, blob, scale, max(k_sigma * noises[-1], floor))
        found.append((frame, iy, ix, value, det.start))
    return found, float(np.median(noises))


def _teacher_value(det: GeometryDetector, maps: list[tuple[np.ndarray, int]],
                   teachers: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """Median blob-map value at the balls the profile was learnt from (full-frame pixels ``teachers``; the
    largest within a pixel, as the maps' peaks and the learning map's differ by up to one), 0 without any."""
    roi = det.base.roi
    y0, x0 = (roi[0].start, roi[1].start) if roi is not None else (0, 0)
    values = [np.empty(0)]
    for (blob, scale), (ty, tx) in zip(maps, teachers, strict=True):
        if len(ty):
            h, w = blob.shape
            y = np.clip((ty - y0) // scale, 1, h - 2)
            x = np.clip((tx - x0) // scale, 1, w - 2)
            values.append(np.max([blob[y + a, x + b] for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0))
    values = np.concatenate(values)
    return float(np.median(values)) if values.size else 0.0


def learn_geometry(images: list[np.ndarray], p: DetectionParameters, mask: np.ndarray | None,
                   roi: tuple[slice, slice] | None, split) -> DetectionParameters:
    """Learn the balls' profiles and the detection thresholds from a few frames.

    Parameters
    ----------
    images : list of arrays
        Grayscale frames.
    p : DetectionParameters
        Resolved parameters (the diameter and polarity known).
    mask, roi
        The plate mask and its bounding box (:func:`.detection._plate_mask`).
    split : callable
        ``split(values) -> float | None``: the value that splits dim candidates (texture, dust) from the balls.

    Returns
    -------
    DetectionParameters
        With ``profile``, ``fine_profile``, ``min_score``, ``threshold``, ``min_mass`` set (the given ones kept),
        or ``p`` unchanged when too few balls are seen to learn from.
    """
    d = p.diameter_px
    learner = GeometryDetector(p, mask, roi, learning=True)
    frames = [learner.prepare(image) for image in images]
    found, noise = _candidates(learner, frames, 5.0)
    values = np.concatenate([f[3] for f in found]) if found else np.empty(0)
    if values.size < 3:
        return p
    cut = split(values)
    ref = float(np.median(values[values > cut])) if cut is not None else float(np.median(values))
    # The balls to learn from: bright (not dim partial rings or dust) and isolated (no neighbour in the patch).
    half = math.ceil(0.75 * d + 2) + RingRefiner.SHIFT + 2
    p1s, p2s = [], []
    starts = []
    teachers = []
    for frame, iy, ix, value, (sx, sy) in found:
        sel = (value > 0.5 * ref) & _isolated(ix.astype(float), iy.astype(float), 1.6 * d)
        teachers.append((iy[sel], ix[sel]))
        if sel.any():
            p1s.append(frame.patches("smooth", iy[sel], ix[sel], half))
            p2s.append(frame.patches("fine", iy[sel], ix[sel], half))
            starts.append((sx[sel], sy[sel]))
    if not p1s or sum(len(v) for v in p1s) < 3:
        return p
    p1 = np.concatenate(p1s)
    p2 = np.concatenate(p2s)
    cx = np.concatenate([v[0] for v in starts])
    cy = np.concatenate([v[1] for v in starts])
    for _ in range(2):
        profile = learn_profile(p1, cx, cy, d)
        o = RingRefiner(profile, d).refine_patches(p1, cx, cy)
        cx, cy = o["dx"], o["dy"]
    fine = learn_profile(p2, cx, cy, d)
    o = RingRefiner(fine, d, iterations=3).refine_patches(p2, cx, cy)
    fine = learn_profile(p2, o["dx"], o["dy"], d)
    profile = learn_profile(p1, o["dx"], o["dy"], d)
    if not profile_shape(fine, d)["ring"]:
        # Filled discs: their intensity centroid is the more precise (the edge fit follows the ringing of the clean
        # synthetic look's compressed edges; measured in docs/recording-format.md, "Ring-imaged balls"); the
        # caller falls back to it.
        logger.info("the balls image as filled discs: located by their intensity centroid")
        return p
    learnt = dataclasses.replace(p, profile=tuple(float(v) for v in profile),
                                 fine_profile=tuple(float(v) for v in fine))
    full = GeometryDetector(learnt, mask, roi)
    # The learning frames serve again: the fit reads their nearly unsmoothed image, which is the same.
    maps = [full.blob_map(frame) for frame in frames]
    # A compressed video's flat background gives thousands of maxima above five times the map's noise; locating
    # them all would take most of the calibration. Only those above a thirtieth of the learning balls' value
    # are candidates, a quarter of the lowest threshold that can follow from them.
    found, noise = _candidates(full, frames, 5.0, maps, 0.03 * _teacher_value(full, maps, teachers))
    # Every candidate located with the learnt profiles. The balls among them are the ones the profile fits on
    # (nearly) every ray; the thresholds are fractions of the balls' own medians. Not of all the candidates
    # above a split of their values: on a sparse plate the texture's candidates outnumber the balls many times
    # over (docs/recording-format.md, "Ring-imaged balls"), the split then falls inside the texture, and thresholds
    # far below the balls' let the matched filter's side lobes around every ball through as balls.
    values, scores, masses, amplitudes, rays = [], [], [], [], []
    for frame, iy, ix, value, (sx, sy) in found:
        if len(iy):
            o = full.locate(frame, iy, ix, (sx, sy))
            values.append(value)
            scores.append(o["score"])
            masses.append(o["mass"])
            amplitudes.append(o["amplitude"])
            rays.append(o["rays"])
    value, score, mass, amplitude, used = (np.concatenate(v) if v else np.empty(0)
                                           for v in (values, scores, masses, amplitudes, rays))
    good = (score >= 0.8) & (used >= 0.8)
    cut = split(value[good]) if good.sum() >= 4 else None
    if cut is not None:
        # A few texture candidates fit by chance, with a value orders of magnitude below the balls'.
        good &= value > cut
    if good.sum() < 3:
        logger.info("the learnt profile fits too few candidates: located by their intensity centroid")
        return p
    ref = float(np.median(value[good]))
    med_score = float(np.median(score[good]))
    # Balls correlate with their profile almost perfectly, a dust speck or a scratch far less: the bound lies 0.3
    # below the balls' median, and at most at 0.6.
    min_score = p.min_score or min(0.6, med_score - 0.3)
    shape = profile_shape(fine, d)
    logger.debug("geometry: profile %s, noise %.2f, %d balls of %d candidates, ball peak %.1f, score %.3f, "
                 "mass %.0f, amplitude %.1f", shape, noise, int(good.sum()), len(value), ref, med_score,
                 float(np.median(mass[good])), float(np.median(amplitude[good])))
    # Low fractions of the balls' medians: a ball shadowed inside a cluster keeps only part of its light
    # (docs/recording-format.md, "Ring-imaged balls").
    return dataclasses.replace(
        learnt, min_score=min_score,
        threshold=p.threshold or max(6 * noise, 0.12 * ref),
        min_mass=p.min_mass or 0.08 * float(np.median(mass[good])),
        min_amplitude=p.min_amplitude or 0.12 * float(np.median(amplitude[good])))
