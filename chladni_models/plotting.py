"""Figures of plate models (matplotlib, non-interactive backend)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .fileio import atomic_path
from .plate_model import PlateModel

__all__ = ["plot_fields"]


def plot_fields(model: PlateModel, path: str | os.PathLike[str], max_arrows: int = 21,
                title: str | None = None) -> Path:
    """Write a quiver grid of every note's mean-displacement field (the lab paper's Fig. 7) to a PNG.

    Fields differ in strength by two orders of magnitude, so each panel scales its arrows to its own
    95th percentile of ``|d|`` (given in the panel title), and the colour gives ``|d|`` in mm on one log scale
    shared by all panels. At most ``max_arrows x max_arrows`` nodes are drawn. Image y points down, as the
    camera sees the plate.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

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
    cols = min(8, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(1.9 * cols + 1.0, 2.0 * rows + 0.5), squeeze=False,
                             layout="constrained")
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
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        row = model.notes.iloc[i]
        ax.set_title(f"{i} {row['name']} {row['frequency_hz'] / 1000:.2f} kHz\narrow = {p95:.2g} mm",
                     fontsize=7)
    if quiv is not None:
        cbar = fig.colorbar(quiv, ax=axes.ravel().tolist(), shrink=0.5, pad=0.01)
        cbar.set_label("|mean displacement| per play (mm)")
    fig.suptitle(title or f"Mean displacement per play, {n} notes, plate {w:g} x {h:g} mm (y down)")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path
