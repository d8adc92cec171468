"""Figures that say whether a plate model looks like a real plate, and the ranges in which the lab's real plates lie."""

from __future__ import annotations

import math

import numpy as np

from chladni_models.plates.model import PlateModel

__all__ = ["REAL_PLATE_RANGES", "plate_statistics"]

#: Accepted ranges for a realistic plate: each holds the figure of the lab's two real plates with a margin (their
#: values: docs/plate-model-format.md, "Realism").
REAL_PLATE_RANGES = {
    "median_displacement_mm": (0.04, 0.25),
    "p95_best_displacement_mm": (0.4, 3.0),
    "median_noise_ratio": (0.15, 0.45),
    "median_abs_correlation": (0.0, 0.25),
    "controllable_fraction": (0.95, 1.0),
}


def plate_statistics(model: PlateModel, grid: int = 21, n_directions: int = 16,
                     min_push_mm: float = 0.02, inner_fraction: float = 0.8) -> dict[str, float]:
    """Realism figures of a plate model, computed on a ``grid x grid`` lattice over the plate like the lab's maps.

    Returns
    -------
    dict
        ``median_displacement_mm``: median over notes and nodes of ``|d|``;
        ``p95_best_displacement_mm``: 95th percentile over nodes of the largest ``|d|`` over notes;
        ``median_noise_ratio``: median of RMS noise length ``sqrt(std_x^2 + std_y^2)`` over ``|d|``;
        ``median_abs_correlation``: median over note pairs of ``|corr|`` of the fields (dx and dy stacked);
        ``controllable_fraction``: share of the nodes in the central ``inner_fraction`` of the plate where, in
        each of ``n_directions`` directions, some note pushes a particle at least ``min_push_mm``.
        A model without supported nodes (all NaN) gives NaN for every figure.
    """
    if not model.supported.any():
        return dict.fromkeys(REAL_PLATE_RANGES, math.nan)
    w, h = model.plate_size_mm
    g = np.linspace(0.0, 1.0, grid)
    m = model if (model.grid_shape == (grid, grid) and np.allclose(model.x_mm, g * w)
                  and np.allclose(model.y_mm, g * h)) else model.resampled(g * w, g * h)
    u, v = m.dx_mm, m.dy_mm
    noise = np.hypot(m.std_x_mm, m.std_y_mm)
    mag = np.hypot(u, v)
    ok = np.isfinite(mag)
    flat = np.concatenate([u.reshape(m.n_notes, -1), v.reshape(m.n_notes, -1)], axis=1)
    keep = np.all(np.isfinite(flat), axis=0)
    corr = np.corrcoef(flat[:, keep])
    iu = np.triu_indices(m.n_notes, 1)
    theta = 2 * np.pi * np.arange(n_directions) / n_directions
    proj = u[..., None] * np.cos(theta) + v[..., None] * np.sin(theta)
    reach = np.nanmax(proj, axis=0) >= min_push_mm
    margin = (1 - inner_fraction) / 2
    inner = (g >= margin - 1e-9) & (g <= 1 - margin + 1e-9)
    controllable = np.all(reach, axis=-1)[np.ix_(inner, inner)]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = noise[ok] / mag[ok]
    return {
        "median_displacement_mm": float(np.median(mag[ok])),
        "p95_best_displacement_mm": float(np.percentile(np.nanmax(mag, axis=0), 95)),
        "median_noise_ratio": float(np.median(ratio[np.isfinite(ratio)])),
        "median_abs_correlation": float(np.median(np.abs(corr[iu]))),
        "controllable_fraction": float(controllable.mean()),
    }
