"""Frames of published footage: an animated GIF with coloured presentation overlays painted over.

The lab publishes its experiments as GIFs for presentations, with coloured overlays drawn on the grey camera
image (the outline of a target shape, arrows of a note's field). :func:`overlay_free_frames` gives grey frames
in which every coloured pixel is painted over from its grey surroundings, so that the tracker sees the plate;
balls under an overlay come back smeared and are usually rejected as not ring-shaped.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import InputError

__all__ = ["overlay_free_frames"]


def overlay_free_frames(path: str | os.PathLike[str], *, saturation: int = 60) -> list[np.ndarray]:
    """Grey frames (uint8, height x width) of an animated image with its coloured overlays painted over.

    Parameters
    ----------
    path : path-like
        An animated GIF (or another animation OpenCV reads).
    saturation : int
        A pixel whose colour channels differ by more than this (grey levels) is an overlay.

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
    frames = []
    kernel = np.ones((3, 3), np.uint8)
    for frame in animation.frames:
        colour = frame[..., :3].astype(np.int16)
        grey = colour.mean(axis=2).astype(np.uint8)
        overlay = (colour.max(axis=2) - colour.min(axis=2)) > saturation
        # Grown by a pixel: the overlays' anti-aliased edges are paler than their cores.
        frames.append(cv2.inpaint(grey, cv2.dilate(overlay.astype(np.uint8), kernel), 3, cv2.INPAINT_TELEA))
    return frames
