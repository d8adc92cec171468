"""Frames of published footage: an animated GIF with coloured presentation overlays painted over, and the balls
counted through the overlays.

The lab publishes its experiments as GIFs for presentations, with coloured overlays drawn on the grey camera
image (the outline of a target shape, arrows of a note's field). :func:`read_footage` gives grey frames in which
every coloured pixel is painted over from its grey surroundings, so that the tracker sees the plate, and the
masks of those pixels. Only the coloured pixels are painted: a ball that a thin line crosses keeps the rest of
its ring (the pale, anti-aliased edges of the lines stay, and fail the shape tests as they are no ring), while a
ball wholly under an overlay comes back as a smear, rejected as not ring-shaped.

An opaque overlay hides the balls under it, and the outline of a target shape lies where the balls assemble, so
the balls seen per frame follow the overlays. :func:`ball_counts` counts the balls present: those seen, and those
a frame before or after saw that have gone under an overlay (their expected position, moved with their
neighbours, at least half covered).
"""

from __future__ import annotations

import os

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError

__all__ = ["ball_counts", "overlay_free_frames", "read_footage"]


def read_footage(path: str | os.PathLike[str], *,
                 saturation: int = 60) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Grey frames of an animated image with its coloured overlays painted over, and the overlays' masks.

    Parameters
    ----------
    path : path-like
        An animated GIF (or another animation OpenCV reads).
    saturation : int
        A pixel whose colour channels differ by more than this (grey levels) is an overlay.

    Returns
    -------
    frames : list of numpy.ndarray
        uint8, height x width, one per frame of the animation.
    overlays : list of numpy.ndarray
        bool, height x width: the pixels painted over in each frame.

    Raises
    ------
    InputError
        For a file that cannot be read as an animation.
    """
    import cv2

    try:
        ok, animation = cv2.imreadanimation(str(path))
    except cv2.error as exc:
        raise InputError(path, f"unreadable animation ({exc.msg.strip() if hasattr(exc, 'msg') else exc})") from None
    if not ok or not animation.frames:
        raise InputError(path, "unreadable animation (no frame decodes)")
    frames, overlays = [], []
    for frame in animation.frames:
        colour = frame[..., :3].astype(np.int16)
        grey = colour.mean(axis=2).astype(np.uint8)
        overlay = (colour.max(axis=2) - colour.min(axis=2)) > saturation
        # Not grown to take the overlays' paler anti-aliased edges as well: on the shared footage that painted over
        # the ring of every ball next to a line, and more balls were lost (docs/recording-format.md, "Ring-imaged
        # balls").
        frames.append(cv2.inpaint(grey, overlay.astype(np.uint8), 3, cv2.INPAINT_TELEA))
        overlays.append(overlay)
    return frames, overlays


def overlay_free_frames(path: str | os.PathLike[str], *, saturation: int = 60) -> list[np.ndarray]:
    """Grey frames (uint8, height x width) of an animated image with its coloured overlays painted over.

    The frames of :func:`read_footage`, without the masks; same parameters and errors.
    """
    return read_footage(path, saturation=saturation)[0]


def _covered_maps(overlays: list[np.ndarray], radius_px: float) -> list[np.ndarray]:
    """Per frame, the share (0-1, float32 height x width) of the disc of ``radius_px`` about each pixel that the
    overlay covers (beyond the image counts as uncovered); all zeros for a frame without overlay."""
    import cv2

    r = int(np.ceil(radius_px))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = (xx**2 + yy**2 <= radius_px**2).astype(np.float32)
    disc /= disc.sum()
    return [cv2.filter2D(m.astype(np.float32), -1, disc, borderType=cv2.BORDER_CONSTANT) if m.any()
            else np.zeros(m.shape, np.float32) for m in overlays]


def _covered_share(share: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """The covered share (a map of :func:`_covered_maps`) at points ``xy`` (n x 2, px); off the image: 0."""
    out = np.zeros(len(xy))
    if not len(xy):
        return out
    col = np.round(xy[:, 0]).astype(int)
    row = np.round(xy[:, 1]).astype(int)
    inside = (col >= 0) & (col < share.shape[1]) & (row >= 0) & (row < share.shape[0])
    out[inside] = share[row[inside], col[inside]]
    return out


def _hidden_pass(detections: list[np.ndarray], shares: list[np.ndarray], order: range, max_step_px: float,
                 covered: float) -> dict[int, np.ndarray]:
    """One pass through the frames in ``order``: the expected positions (px) of the balls hidden in each frame."""
    from chladni_models.tracking.linking import predictive_match

    hidden: dict[int, np.ndarray] = {}
    known = np.empty((0, 2))
    for k in order:
        seen = detections[k]
        match_known, _, expected = predictive_match(known, seen, max_step_px)
        lost = np.setdiff1d(np.arange(len(known)), match_known)
        # A ball not seen again is under an overlay if half its disc is; anywhere else it has gone (or was missed),
        # and keeping it would count it again where it reappears.
        under = lost[_covered_share(shares[k], expected[lost]) >= covered]
        hidden[k] = expected[under]
        known = np.vstack([seen, hidden[k]])
    return hidden


def ball_counts(detections: list[np.ndarray], overlays: list[np.ndarray], diameter_px: float, *,
                max_step_px: float | None = None, covered: float = 0.5) -> pd.DataFrame:
    """The balls present in each frame of footage with opaque overlays: those seen and those hidden under one.

    A ball counts as hidden in frame ``k`` when a frame before or after ``k`` saw it (or knew it hidden), it
    is not seen in ``k``, and its expected position in ``k`` is at least ``covered`` under the overlay. The
    expected position follows the ball's neighbours, as :func:`~chladni_models.tracking.linking.link_pairs`
    predicts it: a hidden ball moves with the balls around it while a note plays. The frames are passed
    forwards and backwards (a ball under an overlay from the first frame is known from where it comes out), and
    a ball both passes hide is counted once.

    Parameters
    ----------
    detections : list of numpy.ndarray
        Per frame, the balls seen, n_k x 2 (x_px, y_px).
    overlays : list of numpy.ndarray
        Per frame, bool height x width: the overlay's pixels (:func:`read_footage`), in the detections' pixels.
    diameter_px : float
        The balls' diameter.
    max_step_px : float, optional
        Furthest a ball moves from one frame to the next (default: one diameter).
    covered : float
        Share of a ball's disc under the overlay for it to count as hidden (default: a half).

    Returns
    -------
    pandas.DataFrame
        One row per frame: ``frame``, ``seen`` (balls detected), ``hidden`` (balls under the overlay),
        ``balls`` (their sum).

    Raises
    ------
    ValueError
        For detections and overlays of different lengths, or a non-positive size.
    """
    from scipy.spatial import cKDTree

    if len(detections) != len(overlays):
        raise ValueError(f"{len(detections)} frames of detections but {len(overlays)} overlays")
    if not diameter_px > 0 or (max_step_px is not None and not max_step_px > 0) or not 0 < covered <= 1:
        raise ValueError("diameter_px and max_step_px must be positive and covered in (0, 1]")
    step = diameter_px if max_step_px is None else max_step_px
    seen = [np.asarray(d, float).reshape(-1, 2) for d in detections]
    n = len(seen)
    # The covered share of every pixel, once for both passes.
    shares = _covered_maps(overlays, diameter_px / 2)
    forward = _hidden_pass(seen, shares, range(n), step, covered)
    backward = _hidden_pass(seen, shares, range(n - 1, -1, -1), step, covered)
    rows = []
    for k in range(n):
        hidden = len(forward[k]) + len(backward[k])
        if len(forward[k]) and len(backward[k]):
            # The same ball hidden in both passes: within a radius of each other.
            d, _ = cKDTree(forward[k]).query(backward[k])
            hidden -= int((d < diameter_px / 2).sum())
        rows.append((k, len(seen[k]), hidden, len(seen[k]) + hidden))
    return pd.DataFrame(rows, columns=["frame", "seen", "hidden", "balls"])
