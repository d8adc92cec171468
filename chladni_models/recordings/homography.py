"""The geometry of a recording: the plate's four corners in the image and the homography between pixels and
plate millimetres (origin at the plate's top-left corner as the camera sees it, x right, y down), which handles a
tilted camera exactly.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from chladni_models.core.errors import InputError

__all__ = ["corner_list", "homography", "mm_to_px", "px_to_mm"]

logger = logging.getLogger(__name__)


_CORNER_NAMES = ("top_left", "top_right", "bottom_right", "bottom_left")


def corner_list(value: Any, source: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Parse the plate's four corners in pixels into an array (4, 2) ordered TL, TR, BR, BL.

    Parameters
    ----------
    value : mapping or sequence
        ``{"top_left": [x, y], "top_right": ..., "bottom_right": ..., "bottom_left": ...}``, a list of four
        ``[x, y]`` in that order, or eight numbers.
    source : path-like, optional
        Named in errors.
    """
    try:
        if isinstance(value, Mapping):
            pts = [value[name] for name in _CORNER_NAMES]
        else:
            pts = list(value)
            if len(pts) == 8 and not isinstance(pts[0], Sequence):
                pts = [pts[0:2], pts[2:4], pts[4:6], pts[6:8]]
        arr = np.asarray(pts, dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(source, f"plate corners must be four [x, y] pixel pairs (TL, TR, BR, BL): {exc!r}") from None
    if arr.shape != (4, 2) or not np.all(np.isfinite(arr)):
        raise InputError(source, f"plate corners must be four finite [x, y] pixel pairs, got shape {arr.shape}")
    # Convex, clockwise on screen (y down), non-degenerate.
    cross = []
    for k in range(4):
        a, b, c = arr[k], arr[(k + 1) % 4], arr[(k + 2) % 4]
        cross.append((b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]))
    if not all(v > 0 for v in cross):
        raise InputError(source, "plate corners do not form a convex quadrilateral in the order top-left, "
                                 "top-right, bottom-right, bottom-left")
    return arr


def homography(corners_px: np.ndarray, plate_size_mm: tuple[float, float]) -> np.ndarray:
    """The 3x3 homography that maps pixel coordinates to plate mm.

    Parameters
    ----------
    corners_px : array (4, 2)
        Plate corners TL, TR, BR, BL in pixels.
    plate_size_mm : (float, float)
        Plate width and height, mm.

    Returns
    -------
    array (3, 3)
        ``H`` with ``[x_mm, y_mm, 1] ~ H @ [x_px, y_px, 1]``.
    """
    w, h = plate_size_mm
    dst = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    return _solve_homography(np.asarray(corners_px, float), dst)


def _solve_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    a = []
    b = []
    for (x, y), (u, v) in zip(src, dst, strict=True):
        a.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        b.append(u)
        a.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        b.append(v)
    sol = np.linalg.solve(np.asarray(a, float), np.asarray(b, float))
    return np.append(sol, 1.0).reshape(3, 3)


def _apply(h: np.ndarray, xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    x, y = xy[..., 0], xy[..., 1]
    den = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return np.stack([(h[0, 0] * x + h[0, 1] * y + h[0, 2]) / den,
                     (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / den], axis=-1)


def px_to_mm(h_px_to_mm: np.ndarray, xy_px: np.ndarray) -> np.ndarray:
    """Map pixel positions (..., 2) to plate mm (..., 2) with the homography from :func:`homography`."""
    return _apply(h_px_to_mm, xy_px)


def mm_to_px(h_px_to_mm: np.ndarray, xy_mm: np.ndarray) -> np.ndarray:
    """Map plate positions in mm (..., 2) to pixels (..., 2) (inverse of :func:`px_to_mm`)."""
    return _apply(np.linalg.inv(h_px_to_mm), xy_mm)
