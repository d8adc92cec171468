"""Packed and touching balls: pushing balls apart to a separation (:func:`separate_balls`), which balls touch
(:func:`touching_mask`), and the dense-cluster frames of the tracker's acceptance (:func:`cluster_frames`: balls
packed touching in a disc, drawn by the synthetic camera).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from chladni_models.recordings.camera import SyntheticCamera
from chladni_models.recordings.homography import mm_to_px
from chladni_models.recordings.look import (
    SHADOWED_LIGHT,
)

__all__ = ["cluster_frames", "separate_balls", "touching_mask"]

logger = logging.getLogger(__name__)


def separate_balls(xy: np.ndarray, sep_mm: float, iterations: int = 8, mates: np.ndarray | None = None,
                   contact_mm: np.ndarray | None = None, slack: float = 1.001) -> np.ndarray:
    """Push balls closer than ``sep_mm`` apart (each moves half the overlap, to ``slack`` times ``sep_mm``).

    ``mates`` (n,) gives each ball's touching partner (an index, -1 for none): partners are not pushed apart but
    set to their contact distance ``contact_mm`` (n,) instead (each moves half the difference).
    """
    from scipy.spatial import cKDTree

    xy = xy.copy()
    for _ in range(iterations):
        if len(xy) < 2:
            break
        pairs = cKDTree(xy).query_pairs(sep_mm, output_type="ndarray")
        if mates is not None and len(pairs):
            pairs = pairs[mates[pairs[:, 0]] != pairs[:, 1]]
        if not len(pairs) and mates is None:
            break
        moves = np.zeros_like(xy)
        if len(pairs):
            i, j = pairs[:, 0], pairs[:, 1]
            d = xy[j] - xy[i]
            dist = np.hypot(d[:, 0], d[:, 1])
            dist = np.where(dist < 1e-9, 1e-9, dist)
            push = ((sep_mm * slack - dist) / 2 / dist)[:, None] * d
            np.add.at(moves, i, -push)
            np.add.at(moves, j, push)
        if mates is not None:
            i = np.nonzero(mates > np.arange(len(xy)))[0]
            j = mates[i]
            d = xy[j] - xy[i]
            dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
            pull = ((contact_mm[i] - dist) / 2 / dist)[:, None] * d
            moves[i] -= pull
            moves[j] += pull
            if not len(pairs) and np.all(np.abs(contact_mm[i] - dist) < 1e-6):
                break
        xy += moves
    return xy


def touching_mask(xy_mm: np.ndarray, diameter_mm: np.ndarray | float, tolerance_mm: float = 0.03) -> np.ndarray:
    """Which balls touch another: centres closer than the sum of the radii plus ``tolerance_mm``.

    Parameters
    ----------
    xy_mm : ndarray, shape (P, 2)
        Ball centres, mm.
    diameter_mm : ndarray, shape (P,), or float
        Ball diameters, mm.
    tolerance_mm : float
        Gap still counted as contact, mm.

    Returns
    -------
    ndarray of bool, shape (P,)
    """
    from scipy.spatial import cKDTree

    xy = np.asarray(xy_mm, float).reshape(-1, 2)
    d = np.broadcast_to(np.asarray(diameter_mm, float), (len(xy),))
    out = np.zeros(len(xy), bool)
    if len(xy) < 2:
        return out
    pairs = cKDTree(xy).query_pairs(float(d.max()) + tolerance_mm, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        close = np.hypot(*(xy[i] - xy[j]).T) < (d[i] + d[j]) / 2 + tolerance_mm
        out[i[close]] = True
        out[j[close]] = True
    return out


def _pack_disc(rng: np.random.Generator, n: int, disc_mm: float, diameter_mm: float,
               iterations: int = 300) -> np.ndarray:
    """``n`` non-overlapping ball centres (n, 2) mm packed in a disc of diameter ``disc_mm`` about (0, 0).

    Random start, then rounds of a gentle pull towards the centre, pushing overlapping balls apart to contact
    and holding them inside the disc: a disordered cluster in which most balls touch a neighbour, as where
    nodal lines cross.
    """

    room = disc_mm / 2 - diameter_mm / 2
    r = room * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    xy = np.column_stack([r * np.cos(a), r * np.sin(a)])
    for it in range(iterations):
        if it < iterations - 50:
            # A gentle pull (at most 2 um a round) brings neighbours into contact without crystallising.
            rr = np.maximum(np.hypot(xy[:, 0], xy[:, 1]), 1e-9)
            xy -= (np.minimum(rr, 0.002) / rr)[:, None] * xy
        xy = separate_balls(xy, diameter_mm, iterations=4, slack=1.0005)
        rr = np.hypot(xy[:, 0], xy[:, 1])
        out = rr > room
        xy[out] *= (room / rr[out])[:, None]
    return xy


def cluster_frames(px_per_mm: tuple[float, ...] = (10.0, 16.0), *, n_balls: int = 50, disc_mm: float = 6.0,
                   n_frames: int = 5, particle_diameter_mm: float = 0.6, jitter_mm: float = 0.01, seed: int = 0,
                   look: str = "realistic", **look_options: Any) -> dict[float, dict[str, Any]]:
    """The dense-cluster case: ``n_balls`` balls packed in a ``disc_mm`` disc, shadowed, at each camera scale.

    The balls are packed touching (:func:`_pack_disc`) in the middle of a 14 mm square view; between frames each
    ball moves by a Gaussian ``jitter_mm`` (then pushed apart to contact again), so the frames are independent
    looks at one cluster and the uneven sides of the rings turn as the balls roll.

    Parameters
    ----------
    px_per_mm : tuple of float
        Camera scales, pixels per mm (the view is square and untilted: exactly this scale).
    n_balls, disc_mm, particle_diameter_mm : int, float, float
        The cluster: balls, the disc's diameter (mm), the balls' diameter (mm).
    n_frames : int
        Frames per scale.
    jitter_mm : float
        RMS of each ball's move between frames, mm.
    seed : int
        Same seed, same frames and positions.
    look : str
        :data:`LOOKS`; ``**look_options`` as for :class:`SyntheticCamera`.

    Returns
    -------
    dict
        For each scale: ``frames`` uint8 (n_frames, H, W); ``xy_px`` and ``xy_mm`` (n_frames, n_balls, 2) true
        centres (mm in the view, whose origin is its top-left corner); ``shadowed`` and ``touching`` bool
        (n_frames, n_balls); ``light`` (n_frames, n_balls) mean share of the ring light reaching each ball;
        ``diameter_px``; ``px_per_mm``; ``corners_px`` (4, 2).
    """

    view_mm = 14.0
    rng = np.random.default_rng(seed)
    xy0 = _pack_disc(rng, n_balls, disc_mm, particle_diameter_mm)
    tracks = [xy0]
    for _ in range(n_frames - 1):
        xy = tracks[-1] + rng.normal(0, jitter_mm, xy0.shape)
        tracks.append(separate_balls(xy, particle_diameter_mm, iterations=20, slack=1.0005))
    xy_mm = np.array(tracks) + view_mm / 2
    out: dict[float, dict[str, Any]] = {}
    for scale in px_per_mm:
        # The view fills the frame but for a 1 mm border, untilted: its scale is exactly `scale`.
        frame_px = math.ceil((view_mm + 2) * scale)
        lo = (frame_px - 1) / 2 - view_mm * scale / 2
        hi = lo + view_mm * scale
        corners = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
        camera = SyntheticCamera(plate_size_mm=(view_mm, view_mm), frame_px=frame_px,
                                 particle_diameter_mm=particle_diameter_mm, look=look, corners_px=corners,
                                 seed=seed, **look_options)
        frame_rng = np.random.default_rng([seed, round(scale * 1000)])
        frames, light = [], []
        prev = None
        for xy in xy_mm:
            frames.append(camera.render(xy, rng=frame_rng, previous_xy_mm=prev))
            light.append(camera.light(xy).mean(axis=1))
            prev = xy
        light_a = np.array(light)
        out[float(scale)] = {
            "frames": np.array(frames), "xy_mm": xy_mm.copy(),
            "xy_px": mm_to_px(camera.homography_px_to_mm, xy_mm), "light": light_a,
            "shadowed": light_a < SHADOWED_LIGHT,
            "touching": np.array([touching_mask(xy, particle_diameter_mm) for xy in xy_mm]),
            "diameter_px": particle_diameter_mm * camera.px_per_mm, "px_per_mm": camera.px_per_mm,
            "corners_px": corners}
    return out
