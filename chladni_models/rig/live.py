"""Live tracking: each frame to the positions of the P controlled particles on the plate, in mm.

A frame is searched for balls with the project's detector (:func:`chladni_models.tracking.detect_frame`) in one
window around the particles' last positions (the plate box grown by the largest move of a play,
``gate_mm``), the detections are mapped to plate mm through the homography of the plate's corners, and the
identities of the P controlled particles are kept by an optimal assignment (minimum total squared distance,
``scipy.optimize.linear_sum_assignment``) of the detections to their last positions; a detection farther than
``gate_mm`` from a particle is not that particle. A particle that is not found is looked for again at half the
thresholds near its last position; one still not found keeps its last position and counts a missed frame; after
``max_lost_frames`` missed frames in a row it is lost, which ends the episode (the safety rule of ``rig.json``).

Searching a window instead of the frame is what keeps the latency low: one particle at 1024 x 1024 px is a window
of about 200 x 200 px. The detection threshold and minimum mass are calibrated on the first frame
(:func:`chladni_models.tracking.calibrate`) and tuned on the particles in it (:meth:`LiveTracker.tune`). Balls are
located by their intensity centroid (the detector's ``locate="centroid"``), not by fitting the learnt ring profile
that ``chladni track`` uses: the centroid takes a fraction of the fit's time per frame, at an error far below the
arrival tolerance (measured in ``docs/rig.md``, "The live tracker"); the profile also needs several balls to be
learnt.
"""

from __future__ import annotations

import dataclasses
import logging
import warnings
from dataclasses import dataclass

import numpy as np

from chladni_models.recordings.homography import homography, mm_to_px, px_to_mm
from chladni_models.tracking import DetectionParameters, calibrate, detect_frame

__all__ = ["DEFAULT_GATE_MM", "LiveTracker", "TrackState"]

logger = logging.getLogger(__name__)

#: Largest move of a particle in one play that the tracker follows, mm (the lab's balls move at most about 4 mm).
DEFAULT_GATE_MM = 5.0


def _scaled(params: DetectionParameters, factor: float) -> DetectionParameters:
    """``params`` with the detection threshold, the coarse threshold and the minimum mass times ``factor``."""
    return dataclasses.replace(params, threshold=params.threshold * factor, min_mass=params.min_mass * factor,
                               coarse_threshold=params.coarse_threshold * factor)


def _centroid(params: DetectionParameters) -> DetectionParameters:
    """``params`` locating balls by their centroid (fast; see the module's notes) where the detector has a choice."""
    if "locate" in {f.name for f in dataclasses.fields(params)}:
        return dataclasses.replace(params, locate="centroid")
    return params


@dataclass(frozen=True)
class TrackState:
    """Where the tracker has the P controlled particles after a frame.

    Attributes
    ----------
    xy_mm : array (P, 2)
        Positions, mm (a particle not seen in this frame: its last position).
    seen : bool array (P,)
        Found in this frame.
    missed : int array (P,)
        Frames in a row without it.
    lost : bool array (P,)
        Missed for ``max_lost_frames`` frames or more.
    off_plate : bool array (P,)
        Its position lies off the plate.
    detections : int
        Balls detected in the searched window.
    """

    xy_mm: np.ndarray
    seen: np.ndarray
    missed: np.ndarray
    lost: np.ndarray
    off_plate: np.ndarray
    detections: int


class LiveTracker:
    """Keep the identities of P particles from frame to frame and report them in plate mm.

    Parameters
    ----------
    corners_px : array (4, 2)
        The plate's corners TL, TR, BR, BL in the frame, px.
    plate_size_mm : (float, float)
        Plate width and height, mm.
    particle_diameter_mm : float
        Nominal ball diameter, mm.
    dark : bool
        Balls darker than the plate.
    max_lost_frames : int
        Missed frames in a row after which a particle is lost.
    gate_mm : float
        Largest move between two frames that the tracker follows, mm.
    params : DetectionParameters, optional
        Calibrated detection parameters (default: calibrated on the first frame given to :meth:`start`).
    """

    def __init__(self, corners_px: np.ndarray, plate_size_mm: tuple[float, float], particle_diameter_mm: float, *,
                 dark: bool = False, max_lost_frames: int = 10, gate_mm: float = DEFAULT_GATE_MM,
                 params: DetectionParameters | None = None) -> None:
        if max_lost_frames < 1:
            raise ValueError(f"max_lost_frames must be at least 1, got {max_lost_frames}")
        if not gate_mm > 0:
            raise ValueError(f"gate_mm must be positive, got {gate_mm}")
        self.corners_px = np.asarray(corners_px, dtype=float).reshape(4, 2)
        self.plate_size_mm = (float(plate_size_mm[0]), float(plate_size_mm[1]))
        self.h_px_to_mm = homography(self.corners_px, self.plate_size_mm)
        c = self.corners_px
        w, h = self.plate_size_mm
        self.px_per_mm = float((np.linalg.norm(c[1] - c[0]) + np.linalg.norm(c[2] - c[3])) / (2 * w)
                               + (np.linalg.norm(c[3] - c[0]) + np.linalg.norm(c[2] - c[1])) / (2 * h)) / 2
        self.particle_diameter_mm = float(particle_diameter_mm)
        self.max_lost_frames = int(max_lost_frames)
        self.gate_mm = float(gate_mm)
        base = params or DetectionParameters(diameter_px=self.particle_diameter_mm * self.px_per_mm, dark=dark)
        self.params = _centroid(base.resolved())
        self._base_params = self.params
        self.calibrated = bool(self.params.threshold and self.params.min_mass)
        # Context the band-pass needs around a ball at the window's edge, px.
        self._margin_px = int(np.ceil(self.params.smoothing_size_px + self.params.mask_radius_px)) + 2
        self.xy_mm: np.ndarray | None = None
        self.missed: np.ndarray | None = None
        self.tuned = False

    # ------------------------------------------------------------------ detection
    def calibrate(self, frames: list[np.ndarray]) -> DetectionParameters:
        """Set the detection threshold and minimum mass from a few frames (the plate region only)."""
        import cv2

        height, width = frames[0].shape
        mask = np.zeros((height, width), np.uint8)
        cv2.fillConvexPoly(mask, np.round(self.corners_px * 16).astype(np.int32), 1, shift=4)
        fresh = dataclasses.replace(self.params, threshold=0.0, min_mass=0.0, coarse_threshold=0.0)
        with warnings.catch_warnings():
            # Learning the ring profile from one or two balls warns of empty slices; the centroid does not use it.
            warnings.simplefilter("ignore", RuntimeWarning)
            self.params = _centroid(calibrate(list(frames), fresh, mask, None))
        self.calibrated = True
        logger.info("live tracker calibrated: threshold %.1f, min mass %.0f, %.1f px/mm", self.params.threshold,
                    self.params.min_mass, self.px_per_mm)
        return self.params

    def forget_calibration(self) -> None:
        """Calibrate and tune again on the next :meth:`start` (the detection parameters fall back to their start)."""
        self.params = dataclasses.replace(self.params, threshold=self._base_params.threshold,
                                          min_mass=self._base_params.min_mass,
                                          coarse_threshold=self._base_params.coarse_threshold)
        self.calibrated = bool(self.params.threshold and self.params.min_mass)
        self.tuned = False

    def tune(self, frame: np.ndarray, expected_mm: np.ndarray, radius_mm: float) -> float:
        """Scale the calibrated thresholds to the particles at ``expected_mm`` (half the highest level finding all).

        With one or two balls on the plate the calibration cannot tell balls from the texture's maxima and sets
        the thresholds at the texture: every frame then has hundreds of candidates to refine, and takes many times
        as long (``docs/rig.md``, "The live tracker"). The other way round, a ball dimmer than the others (its look,
        the light) can be found with hardly any margin, and lost after its next move. So the calibrated thresholds
        and minimum mass are scaled by powers of 2 (up to 32, down to 1/8) to the highest factor at which every
        particle is still found within ``radius_mm`` of where it is expected. Where that factor is 1 or more, half
        of it is kept: the dimmest controlled ball stays a factor 2 above the thresholds. Below 1 (a ball the
        calibration does not find) the factor itself is kept: half of it would reach the texture (the slow frames
        again), and :meth:`update` looks again at half the thresholds for a particle it does not find. Returns the
        factor kept (relative to the calibration).
        """
        expected = np.asarray(expected_mm, dtype=float).reshape(-1, 2)
        base = self.params

        def finds_all(factor: float) -> bool:
            self.params = _scaled(base, factor)
            return not (self._assign(expected, self.detect(frame, expected), radius_mm) < 0).any()

        best: float | None = None
        if finds_all(1.0):
            best = 1.0
            for factor in (2.0, 4.0, 8.0, 16.0, 32.0):
                if not finds_all(factor):
                    break
                best = factor
        else:
            best = next((f for f in (0.5, 0.25, 0.125) if finds_all(f)), None)
        keep = 1.0 if best is None else best / 2 if best >= 1 else best
        self.params = _scaled(base, keep)
        self.tuned = True
        if best is None:
            logger.info("live tracker: not every particle is found near where it is expected, even at 1/8 of "
                        "the calibrated thresholds; they are kept")
        else:
            logger.info("live tracker thresholds x%g of the calibration (every particle is found up to x%g)", keep,
                        best)
        return keep

    def window(self, frame_shape: tuple[int, int], xy_mm: np.ndarray | None) -> tuple[slice, slice]:
        """The frame region searched for particles last seen at ``xy_mm`` (None: the whole plate), px slices."""
        height, width = frame_shape
        if xy_mm is None:
            pts_px = self.corners_px
        else:
            g = self.gate_mm + self.particle_diameter_mm
            box = np.concatenate([xy_mm + np.array([sx * g, sy * g]) for sx in (-1, 1) for sy in (-1, 1)])
            box = np.clip(box, [-g, -g], [self.plate_size_mm[0] + g, self.plate_size_mm[1] + g])
            pts_px = mm_to_px(self.h_px_to_mm, box)
        m = self._margin_px
        x0 = max(0, int(np.floor(pts_px[:, 0].min())) - m)
        x1 = min(width, int(np.ceil(pts_px[:, 0].max())) + m + 1)
        y0 = max(0, int(np.floor(pts_px[:, 1].min())) - m)
        y1 = min(height, int(np.ceil(pts_px[:, 1].max())) + m + 1)
        return slice(y0, max(y0 + 1, y1)), slice(x0, max(x0 + 1, x1))

    def detect(self, frame: np.ndarray, near_mm: np.ndarray | None = None, *,
               params: DetectionParameters | None = None) -> np.ndarray:
        """Balls in ``frame`` (in the window around ``near_mm``, else on the whole plate), plate mm (n, 2).

        Balls more than a diameter off the plate (the mount, reflections) are left out. ``params`` replaces the
        tracker's detection parameters for this call.
        """
        if not self.calibrated:
            self.calibrate([frame])
        rows, cols = self.window(frame.shape, near_mm)
        found = detect_frame(frame[rows, cols], params or self.params)
        if found.empty:
            return np.empty((0, 2))
        xy_px = np.column_stack([found["x_px"].to_numpy() + cols.start, found["y_px"].to_numpy() + rows.start])
        xy = px_to_mm(self.h_px_to_mm, xy_px)
        d = self.particle_diameter_mm
        inside = (xy[:, 0] >= -d) & (xy[:, 0] <= self.plate_size_mm[0] + d) & (xy[:, 1] >= -d) \
            & (xy[:, 1] <= self.plate_size_mm[1] + d)
        return xy[inside]

    # ------------------------------------------------------------------ identities
    @staticmethod
    def _assign(last_mm: np.ndarray, found_mm: np.ndarray, gate_mm: float) -> np.ndarray:
        """Index into ``found_mm`` of each particle (-1: none within ``gate_mm``), by minimum total squared distance."""
        from scipy.optimize import linear_sum_assignment

        match = np.full(len(last_mm), -1, np.int64)
        if not len(found_mm):
            return match
        d2 = ((last_mm[:, None, :] - found_mm[None, :, :]) ** 2).sum(-1)
        gate2 = gate_mm * gate_mm
        # Pairs beyond the gate may not be chosen: a cost above any sum of allowed ones.
        cost = np.where(d2 <= gate2, d2, gate2 * (len(last_mm) + 1) * 4)
        rows, cols = linear_sum_assignment(cost)
        ok = d2[rows, cols] <= gate2
        match[rows[ok]] = cols[ok]
        return match

    def start(self, frame: np.ndarray, expected_mm: np.ndarray, *, radius_mm: float | None = None) -> TrackState:
        """Take the P particles nearest to ``expected_mm`` (P, 2) in ``frame`` (the whole plate) as the controlled ones.

        ``radius_mm`` (default: the plate's diagonal) bounds how far from its expected place a particle may be.
        A particle not found keeps its expected position and counts one missed frame. The first start calibrates
        the detector (when it is not yet) and :meth:`tune` s it on the particles found.
        """
        expected = np.asarray(expected_mm, dtype=float).reshape(-1, 2)
        gate = float(np.hypot(*self.plate_size_mm)) if radius_mm is None else float(radius_mm)
        if not self.calibrated:
            self.calibrate([frame])
        found = self.detect(frame, None)
        if not self.tuned:
            match = self._assign(expected, found, gate)
            if (match >= 0).all():
                self.tune(frame, found[match], self.particle_diameter_mm)
            else:
                # A particle below the calibrated thresholds: the thresholds are lowered until a ball is found
                # within a few diameters of where each particle is expected (no farther: lower thresholds find
                # texture too).
                self.tune(frame, expected, min(gate, 3 * self.particle_diameter_mm))
            found = self.detect(frame, None)
        match = self._assign(expected, found, gate)
        self.xy_mm = expected.copy()
        self.missed = np.zeros(len(expected), np.int64)
        return self._apply(found, match)

    def update(self, frame: np.ndarray) -> TrackState:
        """Follow the particles into ``frame``; see :class:`TrackState`."""
        if self.xy_mm is None:
            raise RuntimeError("start the tracker before updating it")
        found = self.detect(frame, self.xy_mm)
        match = self._assign(self.xy_mm, found, self.gate_mm)
        missing = match < 0
        if missing.any():
            # A ball can be dimmer in one frame than in the others (its look as it rolls, the light): looked for
            # again at half the thresholds, near where the missing particles were, before it counts as missed.
            again = self.detect(frame, self.xy_mm[missing], params=_scaled(self.params, 0.5))
            # Only the balls no seen particle took: the seen ones keep theirs.
            for xy in found[match[~missing]]:
                again = again[np.hypot(*(again - xy).T) > 0.5 * self.particle_diameter_mm]
            extra = self._assign(self.xy_mm[missing], again, self.gate_mm)
            if (extra >= 0).any():
                n_found = len(found)
                found = np.concatenate([found, again])
                match = match.copy()
                match[np.flatnonzero(missing)[extra >= 0]] = n_found + extra[extra >= 0]
        return self._apply(found, match)

    def _apply(self, found: np.ndarray, match: np.ndarray) -> TrackState:
        assert self.xy_mm is not None and self.missed is not None
        seen = match >= 0
        self.xy_mm = self.xy_mm.copy()
        self.xy_mm[seen] = found[match[seen]]
        self.missed = np.where(seen, 0, self.missed + 1)
        x, y = self.xy_mm[:, 0], self.xy_mm[:, 1]
        off = (x < 0) | (x > self.plate_size_mm[0]) | (y < 0) | (y > self.plate_size_mm[1])
        return TrackState(xy_mm=self.xy_mm.copy(), seen=seen, missed=self.missed.copy(),
                          lost=self.missed >= self.max_lost_frames, off_plate=off, detections=len(found))
