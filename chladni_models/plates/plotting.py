"""Figures of plate models (matplotlib, non-interactive backend), and the conventions every plate figure shares.

:func:`plot_fields` draws every note's mean-displacement field as a quiver grid (the lab paper's Fig. 7; used by
``chladni info --plot`` and the report). The helpers give every figure of the plate the same look: axes in mm
with the origin at the plate's top-left corner as the camera sees it (y down, :func:`plate_axes`), notes by name
and frequency (:func:`note_label`), and files in the format their suffix asks for (:data:`FIGURE_FORMATS`,
:func:`check_figure_path`, :func:`save_figure`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import atomic_path, check_output_file, interrupts_deferred
from chladni_models.plates.model import PlateModel

__all__ = ["FIGURE_FORMATS", "check_figure_path", "note_label", "plate_axes", "plot_fields", "save_figure"]

#: Figure file suffixes and the format matplotlib writes for each.
FIGURE_FORMATS = {".png": "png", ".pdf": "pdf", ".svg": "svg"}


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (figures are only written to files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def check_figure_path(path: str | os.PathLike[str]) -> str:
    """The format a figure at ``path`` is written in (from its suffix), checked before any work starts.

    Raises
    ------
    InputError
        An unsupported suffix (supported: :data:`FIGURE_FORMATS`), or a path that cannot be written
        (:func:`chladni_models.core.fileio.check_output_file`).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FIGURE_FORMATS:
        given = f"'{path.suffix}'" if path.suffix else "no suffix"
        raise InputError(path, f"unsupported figure format ({given}); use {', '.join(FIGURE_FORMATS)}")
    check_output_file(path)
    return FIGURE_FORMATS[suffix]


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 110, **options: Any) -> Path:
    """Write ``fig`` atomically in the format of the suffix of ``path`` (:func:`check_figure_path`), then close it."""
    fmt = check_figure_path(path)
    try:
        # An interrupt inside matplotlib's writer ends in a traceback from within it: it waits for the write.
        with atomic_path(path) as tmp, interrupts_deferred():
            fig.savefig(tmp, dpi=dpi, format=fmt, **options)
    finally:
        pyplot().close(fig)
    return Path(path)


def note_label(notes: pd.DataFrame, note: int, index: bool = False) -> str:
    """A note as a reader knows it: ``"D8, 4.70 kHz"`` (``index``: ``"D8, 4.70 kHz (note 26)"``)."""
    row = notes.iloc[int(note)]
    text = f"{row['name']}, {row['frequency_hz'] / 1000:.2f} kHz"
    return f"{text} (note {int(note)})" if index else text


def plate_axes(ax: Any, plate_size_mm: tuple[float, float], *, xlabel: bool = True, ylabel: bool = True,
               ticks_mm: float | None = None, fontsize: float | None = None,
               view_mm: tuple[float, float, float, float] | None = None) -> None:
    """Set up ``ax`` as the plate: limits 0..W and 0..H mm (or ``view_mm = (x0, x1, y0, y1)``, a part of it), y
    down (as the camera sees it), equal aspect, ticks every ``ticks_mm`` (default: a quarter of the width shown,
    rounded to 1, 2.5 or 5 times a power of ten) and the axis labels ``x (mm)``/``y (mm, down)``."""
    w, h = plate_size_mm
    x0, x1, y0, y1 = view_mm if view_mm is not None else (0.0, w, 0.0, h)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y1, y0)
    ax.set_aspect("equal")
    step = ticks_mm or _nice_step(max(x1 - x0, y1 - y0) / 4)
    ax.set_xticks(np.arange(math.ceil(x0 / step) * step, x1 + 1e-9, step))
    ax.set_yticks(np.arange(math.ceil(y0 / step) * step, y1 + 1e-9, step))
    if fontsize is not None:
        ax.tick_params(labelsize=fontsize, length=2, pad=1)
    if xlabel:
        ax.set_xlabel("x (mm)", fontsize=fontsize, labelpad=1 if fontsize else None)
    if ylabel:
        ax.set_ylabel("y (mm, down)", fontsize=fontsize, labelpad=1 if fontsize else None)


def _nice_step(raw: float) -> float:
    """The 1-2.5-5 multiple of a power of ten nearest above ``raw`` (a 50 mm plate: ticks every 25 mm)."""
    power = 10.0 ** math.floor(math.log10(raw))
    for m in (1, 2.5, 5, 10):
        if m * power >= raw * 0.999:
            return m * power
    return 10 * power


def plot_fields(model: PlateModel, path: str | os.PathLike[str], max_arrows: int = 21,
                title: str | None = None) -> Path:
    """Write a quiver grid of every note's mean-displacement field (the lab paper's Fig. 7).

    One panel per note, titled with the note's name and frequency. Fields differ in strength by two orders of
    magnitude, so each panel scales its arrows to its own 95th percentile of ``|d|`` (given under the panel
    title: an arrow of that length spans 0.9 grid spacings), and the colour gives ``|d|`` in mm on one log scale
    shared by all panels (the colour bar). At most ``max_arrows x max_arrows`` nodes are drawn. Every panel has
    its axes in mm, y down as the camera sees the plate.

    Parameters
    ----------
    model : PlateModel
    path : path-like
        Output file; its suffix picks the format (``.png``, ``.pdf`` or ``.svg``).
    max_arrows : int
        Arrows per axis at most.
    title : str, optional
        Figure title (default: what is shown, the plate size and the number of notes).

    Raises
    ------
    InputError
        An unsupported suffix or an output that cannot be written (checked before drawing).
    """
    from matplotlib.colors import LogNorm

    check_figure_path(path)
    plt = pyplot()
    ny, nx = model.grid_shape
    sy = max(1, math.ceil(ny / max_arrows))
    sx = max(1, math.ceil(nx / max_arrows))
    xs, ys = model.x_mm[::sx], model.y_mm[::sy]
    gx, gy = np.meshgrid(xs, ys)
    u = model.dx_mm[:, ::sy, ::sx]
    v = model.dy_mm[:, ::sy, ::sx]
    mag = np.hypot(u, v)
    finite = mag[np.isfinite(mag) & (mag > 0)]
    hi = float(np.percentile(finite, 99.5)) if finite.size else 1.0
    norm = LogNorm(vmin=max(hi / 300.0, 1e-4), vmax=hi)
    spacing = min(xs[1] - xs[0] if xs.size > 1 else 1.0, ys[1] - ys[0] if ys.size > 1 else 1.0)
    n = model.n_notes
    # Six columns: at a page's 1150 px each panel's title is still about 10 px high (eight made it 6 px).
    cols = min(6, n)
    rows = math.ceil(n / cols)
    # Fixed margins (no constrained layout: laying out some 50 panels with their tick labels costs seconds).
    width_in, height_in = 2.1 * cols + 1.3, 2.25 * rows + 1.4
    fig, axes = plt.subplots(rows, cols, figsize=(width_in, height_in), squeeze=False)
    fig.subplots_adjust(left=0.55 / width_in, right=1 - 1.25 / width_in, bottom=0.45 / height_in,
                        top=1 - 1.35 / height_in, wspace=0.28, hspace=0.42)
    w, h = model.plate_size_mm
    quiv = None
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.axis("off")
            continue
        m = mag[i][np.isfinite(mag[i])]
        p95 = float(np.percentile(m, 95)) if m.size else 0.0
        scale = (p95 if p95 > 0 else 1.0) / (0.9 * spacing)
        quiv = ax.quiver(gx, gy, u[i], v[i], np.clip(mag[i], norm.vmin, None), cmap="viridis", norm=norm,
                         angles="xy", scale_units="xy", scale=scale, width=0.012)
        # Tick labels in mm on every panel; the axis names on the left column and the lowest panel of each column.
        plate_axes(ax, (w, h), xlabel=i + cols >= n, ylabel=i % cols == 0, fontsize=7)
        note = f"{model.notes['name'].iloc[i]}, {model.notes['frequency_hz'].iloc[i] / 1000:.2f} kHz"
        ax.set_title(f"{note}\narrow {p95:.2g} mm" if m.size else f"{note}\nno data", fontsize=9, pad=2)
    if quiv is not None:
        bar_ax = fig.add_axes((1 - 1.0 / width_in, 0.25, 0.18 / width_in, 0.5))
        cbar = fig.colorbar(quiv, cax=bar_ax)
        cbar.set_label("|mean displacement| per play (mm), log scale")
    fig.suptitle((title or f"Mean displacement per play of each of the {n} notes, plate {w:g} x {h:g} mm")
                 + "\nEach panel scales its arrows: the length under its title (the note's 95th percentile of |d|) "
                 "spans 0.9 grid spacings. Colour: |d| on one scale for all panels. y down, as the camera sees the "
                 "plate.", fontsize=10)
    return save_figure(fig, path, dpi=100)
