"""Target points of a shape: a binary mask (array or PNG), a CSV of points, or a built-in shape.

:func:`target_points` places ``n`` points inside a shape at uniform density, scaled so that the larger side of
the shape's bounding box is ``size_mm``, and centred at the origin: where and at what rotation the shape ends up
on the plate is decided later by the alignment (:mod:`.alignment`). Coordinates are mm, x right, y down (a mask's
rows go down the image, as the camera sees it).
"""

from __future__ import annotations

import csv
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from chladni_models.core.errors import InputError

__all__ = ["BUILTIN_SHAPES", "MAX_MASK_PIXELS", "builtin_mask", "read_mask", "read_points_csv", "target_points"]

logger = logging.getLogger(__name__)

#: Names of the built-in shapes (:func:`builtin_mask`).
BUILTIN_SHAPES = ("letter_l", "letter_z", "ring", "square_outline")
#: Pixels of a mask image at most (1000 x 1000: about 3 s to draw its targets).
MAX_MASK_PIXELS = 1_000_000

#: Lloyd iterations of the relaxation: enough for the points to settle to well under a pixel on 100 x 100 masks.
_LLOYD_ITERATIONS = 30


def builtin_mask(name: str, resolution: int = 100) -> np.ndarray:
    """The mask of a built-in shape, bool array (resolution, resolution), True inside; rows go down (y).

    Parameters
    ----------
    name : {"letter_l", "letter_z", "ring", "square_outline"}
        The shape. ``letter_l`` is deliberately asymmetric (no rotation maps it onto itself); ``ring`` has every
        rotational symmetry and ``square_outline`` four.
    resolution : int
        Pixels per side (>= 10).
    """
    if name not in BUILTIN_SHAPES:
        raise ValueError(f"unknown shape {name!r}; built-in shapes: {', '.join(BUILTIN_SHAPES)}")
    if resolution < 10:
        raise ValueError(f"resolution must be at least 10 pixels, got {resolution}")
    # Pixel centres in [0, 1] (u right, v down).
    v, u = (np.mgrid[0:resolution, 0:resolution] + 0.5) / resolution
    if name == "letter_l":
        return (u < 0.3) | ((v > 0.75) & (u < 0.7))
    if name == "letter_z":
        diagonal = np.abs((u + v) - 1.0) < 0.2  # the band from the top-right to the bottom-left corner
        return (v < 0.2) | (v > 0.8) | diagonal
    if name == "ring":
        r = np.hypot(u - 0.5, v - 0.5)
        return (r <= 0.5) & (r >= 0.3)
    return (u < 0.2) | (u > 0.8) | (v < 0.2) | (v > 0.8)


def read_mask(path: str | os.PathLike[str]) -> np.ndarray:
    """The mask of a grayscale image file (e.g. PNG), bool array (rows, cols): nonzero pixels are inside.

    Raises
    ------
    InputError
        The file is missing or OpenCV cannot read it as an image.
    """
    import cv2

    if not Path(path).is_file():
        raise InputError(path, "no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(path, "OpenCV cannot read this file as an image")
    if image.size > MAX_MASK_PIXELS:  # the targets are drawn from every pixel inside: minutes for a large image
        raise InputError(path, f"is {image.shape[1]} x {image.shape[0]} px; a mask has at most {MAX_MASK_PIXELS:,} "
                               "pixels (scale it down: the shape is drawn at --size-mm anyway)")
    return image > 0


def read_points_csv(path: str | os.PathLike[str]) -> np.ndarray:
    """The points of a CSV file with columns ``x_mm,y_mm`` (others ignored), array (m, 2) in mm.

    Raises
    ------
    InputError
        The file is missing or unreadable, lacks a column, holds a value that is not a finite number, or no row.
    """
    try:
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            columns = reader.fieldnames or []
            missing = [c for c in ("x_mm", "y_mm") if c not in columns]
            if missing:
                raise InputError(path, f"lacks the column(s) {', '.join(missing)} "
                                       f"(has: {', '.join(columns) or 'none'})")
            rows = [(r["x_mm"], r["y_mm"]) for r in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise InputError(path, f"cannot read the CSV of points: {error}") from None
    try:
        points = np.array(rows, dtype=float).reshape(-1, 2)
    except (TypeError, ValueError):
        raise InputError(path, "x_mm and y_mm must hold numbers") from None
    if points.shape[0] == 0:
        raise InputError(path, "holds no point")
    if not np.all(np.isfinite(points)):
        raise InputError(path, f"row {int(np.flatnonzero(~np.isfinite(points).all(1))[0])} holds a value that is not "
                               "a finite number")
    return points


def _as_mask_or_points(shape: Any) -> tuple[str, np.ndarray]:
    """``("mask", bool (rows, cols))`` or ``("points", (m, 2) mm)`` for any shape :func:`target_points` takes."""
    if isinstance(shape, str) and shape in BUILTIN_SHAPES:
        return "mask", builtin_mask(shape)
    if isinstance(shape, (str, os.PathLike)):
        if Path(shape).suffix.lower() == ".csv":
            return "points", read_points_csv(shape)
        return "mask", read_mask(shape)
    arr = np.asarray(shape)
    if arr.dtype.kind in "bui" and arr.ndim == 2:
        return "mask", arr != 0
    if arr.dtype.kind == "f" and arr.ndim == 2 and arr.shape[1] == 2:
        if arr.shape[0] == 0 or not np.all(np.isfinite(arr)):
            raise ValueError("a point set must hold at least one point, every coordinate finite")
        return "points", arr.astype(float)
    raise ValueError(f"a shape is a built-in name ({', '.join(BUILTIN_SHAPES)}), a PNG or CSV path, a 2-D bool "
                     f"mask or a float array (m, 2) of points; got {type(shape).__name__} {arr.dtype} {arr.shape}")


def _farthest_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` of ``points`` (m, 2), each the farthest from those before it; the first one drawn by rng."""
    chosen = np.empty(n, dtype=np.intp)
    chosen[0] = rng.integers(points.shape[0])
    nearest = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(nearest))
        np.minimum(nearest, np.sum((points - points[chosen[i]]) ** 2, axis=1), out=nearest)
    return chosen


def _relaxed_pixels(pixels: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` distinct pixels (n, 2) spread at uniform density: Lloyd (k-means) relaxation from farthest points.

    Each centre ends on the pixel of its own cluster nearest its centroid, so the points lie inside the mask even
    where the shape is not convex (a ring's centroid can fall in its hole), and two points never share a pixel.
    """
    centres = pixels[_farthest_points(pixels, n, rng)]
    for _ in range(_LLOYD_ITERATIONS):
        labels = cKDTree(centres).query(pixels)[1]
        counts = np.bincount(labels, minlength=n)
        filled = counts > 0  # an empty cluster keeps its centre
        for axis in range(2):
            sums = np.bincount(labels, weights=pixels[:, axis], minlength=n)
            centres[filled, axis] = sums[filled] / counts[filled]
    labels = cKDTree(centres).query(pixels)[1]
    gap = np.sum((pixels - centres[labels]) ** 2, axis=1)
    order = np.lexsort((gap, labels))
    first = order[np.r_[True, labels[order][1:] != labels[order][:-1]]]
    out = np.full_like(centres, np.nan)
    out[labels[first]] = pixels[first]
    used = np.zeros(pixels.shape[0], dtype=bool)
    used[first] = True
    for i in np.flatnonzero(np.isnan(out[:, 0])):
        # A centre that lost every pixel (rare: two centres settled on one spot): the free pixel farthest from
        # the points placed so far keeps the density even and the point inside the mask.
        placed = out[~np.isnan(out[:, 0])]
        far = np.where(used, -np.inf, cKDTree(placed).query(pixels)[0])
        j = int(np.argmax(far))
        out[i], used[j] = pixels[j], True
    return out


def target_points(shape: Any, n_points: int, size_mm: float | None, rng: Any = 0) -> np.ndarray:
    """``n_points`` target points spread at uniform density over a shape, centred at the origin.

    Parameters
    ----------
    shape : str, path, bool array (rows, cols) or float array (m, 2)
        A built-in name (:data:`BUILTIN_SHAPES`), a PNG (any image OpenCV reads; nonzero = inside) or CSV
        (``x_mm,y_mm``) path, a mask (bool or integer array; nonzero = inside, rows going down) or points in mm.
    n_points : int
        How many points (>= 1). A mask must have at least that many inside pixels; a point set at least that
        many points (a subset is chosen by farthest-point sampling).
    size_mm : float or None
        The larger side of the shape's bounding box on the plate, mm. None keeps a point set's own scale (a
        mask needs a size).
    rng : int, numpy Generator or None
        Seed of the placement (the first farthest point); the same seed gives the same points.

    Returns
    -------
    array (n_points, 2)
        Points in mm (x right, y down) with their mean at the origin.

    Raises
    ------
    ValueError
        ``n_points < 1``, a bad size, an empty mask, or too few pixels or points.
    InputError
        An unreadable file (named in the message).
    """
    n = int(n_points)
    if n < 1:
        raise ValueError(f"n_points must be at least 1, got {n_points}")
    if size_mm is not None and not (np.isfinite(size_mm) and size_mm > 0):
        raise ValueError(f"size_mm must be a positive number of mm, got {size_mm}")
    rng = np.random.default_rng(rng)
    kind, data = _as_mask_or_points(shape)
    if kind == "mask":
        if size_mm is None:
            raise ValueError("a mask needs size_mm: its pixels have no size on the plate")
        rows, cols = np.nonzero(data)
        if rows.size == 0:
            raise ValueError("the mask is empty: no pixel is inside the shape")
        if rows.size < n:
            raise ValueError(f"the mask has only {rows.size} inside pixels for {n} points; use a finer mask")
        pixels = np.column_stack([cols + 0.5, rows + 0.5]).astype(float)
        points = _relaxed_pixels(pixels, n, rng)
        extent = max(cols.max() - cols.min(), rows.max() - rows.min()) + 1.0  # pixel edges, not centres
    else:
        if data.shape[0] < n:
            raise ValueError(f"the point set has only {data.shape[0]} points for {n} points")
        points = data if data.shape[0] == n else data[np.sort(_farthest_points(data, n, rng))]
        extent = float(np.ptp(data, axis=0).max())
        if size_mm is not None and extent == 0.0:
            raise ValueError("a point set of one location cannot be scaled to a size")
    scale = 1.0 if size_mm is None else size_mm / extent
    out = (points - points.mean(axis=0)) * scale
    logger.debug("placed %d target points of a %s at %.3g mm per unit", n, kind, scale)
    return out
