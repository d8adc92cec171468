"""Agreement between a plate model and a reference (truth) model, per note and overall."""

from __future__ import annotations

import numpy as np

from chladni_models.plates.model import PlateModel

__all__ = ["compare_models", "weighted_median"]


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """Median of ``values`` with non-negative ``weights`` (NaN when no weight)."""
    values = np.asarray(values, float).ravel()
    weights = np.asarray(weights, float).ravel()
    keep = np.isfinite(values) & np.isfinite(weights) & (weights > 0)
    if not keep.any():
        return float("nan")
    order = np.argsort(values[keep])
    v, w = values[keep][order], weights[keep][order]
    cum = np.cumsum(w)
    return float(v[np.searchsorted(cum, 0.5 * cum[-1])])


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def compare_models(model: PlateModel, reference: PlateModel, inner_fraction: float = 1.0) -> dict:
    """Compare ``model`` with ``reference`` on the reference's grid nodes.

    When the grids differ, ``model`` is interpolated (bilinearly) at the reference's nodes. Notes are matched
    by index. Only nodes where both fields are finite and inside the central ``inner_fraction`` of the plate
    count.

    Returns
    -------
    dict
        ``per_note``: for each note ``rmse_mm`` (RMS length of the vector error), ``relative_rmse``
        (``rmse / RMS |d_ref|``), ``median_angle_error_deg`` (median angle between the fields, weighted by
        ``|d_ref|``), ``noise_std_ratio`` (median of model over reference RMS noise length) and ``n_nodes``;
        overall medians ``median_rmse_mm``, ``median_relative_rmse``, ``p90_relative_rmse``,
        ``median_angle_error_deg``, ``median_noise_std_ratio``, and ``rmse_mm`` over all notes pooled.
    """
    if model.n_notes != reference.n_notes:
        raise ValueError(f"the models have {model.n_notes} and {reference.n_notes} notes")
    same_grid = (np.array_equal(model.x_mm, reference.x_mm) and np.array_equal(model.y_mm, reference.y_mm))
    m = model if same_grid else model.resampled(reference.x_mm, reference.y_mm)
    w, h = reference.plate_size_mm
    margin = (1 - inner_fraction) / 2
    gx, gy = np.meshgrid(reference.x_mm, reference.y_mm)
    region = ((gx >= margin * w - 1e-9) & (gx <= (1 - margin) * w + 1e-9)
              & (gy >= margin * h - 1e-9) & (gy <= (1 - margin) * h + 1e-9))
    per_note = []
    sq_err_all, sq_ref_all = [], []
    for i in range(reference.n_notes):
        du = m.dx_mm[i] - reference.dx_mm[i]
        dv = m.dy_mm[i] - reference.dy_mm[i]
        err2 = du**2 + dv**2
        ref2 = reference.dx_mm[i] ** 2 + reference.dy_mm[i] ** 2
        ok = region & np.isfinite(err2) & np.isfinite(ref2)
        n = int(ok.sum())
        if n == 0:
            rmse = rel = angle = ratio = float("nan")
        else:
            rmse = float(np.sqrt(err2[ok].mean()))
            ref_rms = float(np.sqrt(ref2[ok].mean()))
            rel = rmse / ref_rms if ref_rms > 0 else (0.0 if rmse == 0 else float("inf"))
            a_m = np.arctan2(m.dy_mm[i][ok], m.dx_mm[i][ok])
            a_r = np.arctan2(reference.dy_mm[i][ok], reference.dx_mm[i][ok])
            diff = np.abs(np.angle(np.exp(1j * (a_m - a_r))))
            angle = float(np.degrees(weighted_median(diff, np.sqrt(ref2[ok]))))
            noise_m = np.hypot(m.std_x_mm[i][ok], m.std_y_mm[i][ok])
            noise_r = np.hypot(reference.std_x_mm[i][ok], reference.std_y_mm[i][ok])
            with np.errstate(divide="ignore", invalid="ignore"):
                r = noise_m / noise_r
            r = r[np.isfinite(r)]
            ratio = float(np.median(r)) if r.size else float("nan")
            sq_err_all.append(err2[ok])
            sq_ref_all.append(ref2[ok])
        per_note.append({"note": i, "name": str(reference.notes["name"].iloc[i]), "n_nodes": n,
                         "rmse_mm": _finite_or_none(rmse), "relative_rmse": _finite_or_none(rel),
                         "median_angle_error_deg": _finite_or_none(angle),
                         "noise_std_ratio": _finite_or_none(ratio)})

    def med(key: str, q: float = 50.0) -> float | None:
        vals = np.array([p[key] for p in per_note if p[key] is not None], dtype=float)
        return float(np.percentile(vals, q)) if vals.size else None

    pooled = np.concatenate(sq_err_all) if sq_err_all else np.array([np.nan])
    return {
        "n_notes": reference.n_notes,
        "inner_fraction": inner_fraction,
        "resampled": not same_grid,
        "rmse_mm": _finite_or_none(float(np.sqrt(np.mean(pooled)))),
        "median_rmse_mm": med("rmse_mm"),
        "median_relative_rmse": med("relative_rmse"),
        "p90_relative_rmse": med("relative_rmse", 90.0),
        "median_angle_error_deg": med("median_angle_error_deg"),
        "median_noise_std_ratio": med("noise_std_ratio"),
        "per_note": per_note,
    }
