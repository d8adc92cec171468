"""Fit a plate model from displacement samples: robust 2-D LOESS per note of dx, dy and the noise fields.

Method (see ``docs/fitting.md``)
--------------------------------
For each note, on that note's samples ``(x_mm, y_mm) -> (dx_mm, dy_mm)``:

1. A least-squares LOESS (local polynomial of ``degree`` 1 or 2, tricube weights over the nearest ``span``
   fraction of the samples; the netlib code of Cleveland, Grosse and Shyu through scikit-misc) of ``dx`` and
   of ``dy``.
2. Cleveland's bisquare robustness iterations, with one weight per sample shared by both axes: the residual
   vector is standardised per axis by a *local* robust scale (``1.4826 * median |r|`` over the nearest
   samples, so heteroscedastic noise does not turn the quiet regions' scale into a cutoff for the loud
   ones) and the sample gets ``B(rho / c)`` with ``B(u) = (1 - u^2)^2`` for ``u < 1``, else 0, and
   ``c = 9`` local standard deviations: gross errors (tracking swaps) are rejected while the residuals of
   sharp, under-resolved features (bias, not noise) are not, which a small ``c`` would wrongly discard and
   so smooth the features further. Each iteration refits ``dx`` and ``dy`` with those weights; the first,
   least-squares pilot and all but the last iteration use a coarser kd-tree since they only have to
   expose the outliers.
3. The noise field per axis: a LOESS of the squared residuals (divided by ``delta1 / n`` of the mean fit, so
   the residual variance is not understated by the fit's own degrees of freedom), over the samples not
   rejected as outliers; floored at zero and reported as a standard deviation.
4. The standard error of the mean field at each node: ``sqrt(sum_j l_j^2 sigma_j^2)`` from the local
   regression's equivalent kernel ``l`` (tricube times robustness weights) and the fitted noise variance at
   each sample.
5. Support: ``n_samples`` of a node is the number of samples within the radius that holds ``span * n``
   samples at the plate's mean sample density. A node with fewer than ``support_fraction * span * n`` (the
   data do not surround it), or whose local fit is much noisier than a single sample (``sum l_j^2 > 2``:
   an extrapolation across a gap in clustered data), gets ``n_samples = 0`` and NaN fields: it is never
   extrapolated.

``span="auto"`` selects the span per note from :data:`AUTO_SPANS` by generalised cross-validation (GCV) of the
robustly weighted mean fit, each residual weighted by the plate area its sample stands for (clustered
samples would otherwise pull the choice towards what suits the crowded nodal lines).

Missing-data policy
-------------------
Rows with a NaN or infinite ``x_mm, y_mm, dx_mm, dy_mm`` (or a missing ``note``) are dropped and counted
(``counts_["non_finite"]``); rows outside the plate are dropped and counted (``counts_["off_plate"]``); a
note with fewer than ``min_samples`` usable samples is not fitted (all its nodes unsupported, a warning naming
it); a note with no samples at all is treated the same way. Nothing NaN is ever propagated into a fit. Input
that cannot be fitted at all (missing column, non-integer or unknown note, no usable sample) raises
:class:`InputError`.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import sys
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import pandas as pd

from .errors import InputError
from .fileio import provenance as make_provenance
from .notes import DEFAULT_N_NOTES, NOTE_COLUMNS, chromatic_notes
from .plate_model import PlateModel

__all__ = [
    "AUTO_SPANS",
    "SAMPLE_COLUMNS",
    "NotFittedError",
    "PlateFitter",
    "loess_fit",
    "loess_predict",
    "skmisc_points",
]

logger = logging.getLogger(__name__)

#: Columns a samples table must have (others, e.g. ``recording, play, particle``, are ignored by the fit).
SAMPLE_COLUMNS = ("note", "frequency_hz", "x_mm", "y_mm", "dx_mm", "dy_mm")
#: Candidate spans of ``span="auto"`` (fractions of a note's samples); those leaving too few neighbours for a
#: local fit are skipped.
AUTO_SPANS = (0.004, 0.006, 0.008, 0.011, 0.015, 0.02, 0.03, 0.045, 0.07, 0.1)
#: Bisquare cutoff for the 2-D standardised residual length.
ROBUST_CUTOFF = 9.0
#: Weight floor of rejected samples in the mean fits (keeps every local system solvable).
_WEIGHT_FLOOR = 1e-6
#: Largest sum of squared equivalent-kernel weights of a supported node
#: (2: its standard error is 1.4 times the noise of a single sample).
_MAX_VARIANCE_INFLATION = 2.0
#: ``span="auto"`` skips spans leaving more than this fraction of the supported nodes unstable.
_MAX_UNSTABLE_FRACTION = 0.1
#: Lattice points per axis of the local robust scale.
_SCALE_LATTICE = 17
#: kd-tree cell of the least-squares pilot fit and of the (smoother) noise fits.
_PILOT_CELL = 1.0
_NOISE_CELL = 1.0
#: At most this many neighbours in each local robust scale.
_SCALE_NEIGHBOURS = 100


class NotFittedError(RuntimeError):
    """Raised by :meth:`PlateFitter.predict` and :meth:`PlateFitter.to_model` before :meth:`PlateFitter.fit`."""


# ---------------------------------------------------------------------------------------------- LOESS engine
def skmisc_points(xy: np.ndarray) -> np.ndarray:
    """Lay out 2-D points (n, 2) the way scikit-misc 0.5.3's ``loess`` reads them.

    scikit-misc 0.5.3 reads a 2-D ``x`` column by column (Fortran order) although it is C-ordered, so a plain
    ``(n, 2)`` array is silently scrambled (even ``z = x + 2 y`` is fitted wrongly). Passing the transposed
    data reshaped to ``(n, 2)`` makes the column-major read see the right points. Used for fitting and for
    prediction points alike; ``tests/test_fitting.py`` checks that the workaround is still right.
    """
    xy = np.asarray(xy, dtype=float)
    return np.ascontiguousarray(xy.T).reshape(xy.shape[0], 2)


def loess_fit(xy: np.ndarray, z: np.ndarray, *, span: float, degree: int, weights: np.ndarray | None = None,
              cell: float = 0.2) -> Any:
    """A least-squares (optionally weighted) 2-D LOESS of ``z`` on ``xy`` with scikit-misc's netlib loess.

    Parameters
    ----------
    xy : array (n, 2)
        Sample positions in mm (normal C order; the scikit-misc layout is handled here).
    z : array (n,)
        Response.
    span, degree : float, int
        Fraction of the samples in each local fit, and the local polynomial degree (1 or 2).
    weights : array (n,), optional
        Prior weights (robustness weights).
    cell : float
        kd-tree cell size of the interpolated surface (netlib's ``cell``).

    Returns
    -------
    skmisc.loess.loess
        The fitted object (``outputs.fitted_values``, ``outputs.trace_hat``, ``outputs.one_delta``...).
    """
    from skmisc.loess import loess

    lo = loess(skmisc_points(xy), np.asarray(z, dtype=float), weights=weights, span=float(span),
               degree=int(degree), family="gaussian", normalize=False, cell=cell,
               statistics="approximate", trace_hat="approximate")
    lo.fit()
    return lo


def loess_predict(lo: Any, xy: np.ndarray) -> np.ndarray:
    """Values of a fitted :func:`loess_fit` surface at points ``xy`` (m, 2) inside the data's bounding box."""
    if len(xy) == 0:
        return np.empty(0)
    return np.asarray(lo.predict(skmisc_points(xy)).values, dtype=float)


# ---------------------------------------------------------------------------------------------- per-note fit
def _bisquare(u: np.ndarray) -> np.ndarray:
    return np.where(u < 1.0, (1.0 - np.minimum(u, 1.0) ** 2) ** 2, 0.0)


def _n_params(degree: int) -> int:
    return 3 if degree == 1 else 6


def _min_neighbours(degree: int) -> int:
    # Fewer neighbours than this make the local quadratic unstable where samples cluster (balls gather on the
    # nodal lines, so a small neighbourhood can be nearly collinear).
    return 10 if degree == 1 else 20


def _equivalent_kernel(nodes: np.ndarray, xy: np.ndarray, weights: np.ndarray, q: int, degree: int,
                       tree: Any) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the local-regression operator at ``nodes``: neighbour indices (m, q) and weights l (m, q)."""
    q = min(q, len(xy))
    dist, idx = tree.query(nodes, k=q)
    dist = dist.reshape(len(nodes), q)
    idx = idx.reshape(len(nodes), q)
    radius = np.maximum(dist[:, -1:], 1e-12) * (1.0 + 1e-9)
    w = (1.0 - (dist / radius) ** 3) ** 3 * weights[idx]
    d = xy[idx] - nodes[:, None, :]
    cols = [np.ones_like(d[..., 0]), d[..., 0], d[..., 1]]
    if degree == 2:
        cols += [d[..., 0] ** 2, d[..., 0] * d[..., 1], d[..., 1] ** 2]
    design = np.stack(cols, axis=-1)  # (m, q, p)
    gram = np.einsum("mqi,mq,mqj->mij", design, w, design)
    p = design.shape[-1]
    gram += np.eye(p)[None] * 1e-12 * np.trace(gram, axis1=1, axis2=2)[:, None, None]
    e1 = np.zeros((len(nodes), p, 1))
    e1[:, 0, 0] = 1.0
    try:
        coef = np.linalg.solve(gram, e1)[..., 0]  # (m, p)
    except np.linalg.LinAlgError:
        coef = np.einsum("mij,mj->mi", np.linalg.pinv(gram), e1[..., 0])
    kernel = np.einsum("mqi,mi->mq", design, coef) * w
    return idx, kernel


def _local_scale(xy: np.ndarray, r: np.ndarray, k: int, tree: Any) -> np.ndarray:
    """Robust local scale ``1.4826 * median |r|`` over the ``k`` nearest samples, per column of ``r`` (n, 2).

    Evaluated on a lattice over the samples' bounding box (about 3 mm spacing on a 50 mm plate) and
    interpolated bilinearly at the samples, so gross outliers cannot inflate it and it follows the noise.
    """
    lo = xy.min(axis=0)
    hi = np.maximum(xy.max(axis=0), lo + 1e-9)
    k = int(min(max(k, 15), _SCALE_NEIGHBOURS, len(xy)))
    m = _SCALE_LATTICE
    u = np.linspace(0.0, 1.0, m)
    gx, gy = np.meshgrid(lo[0] + u * (hi[0] - lo[0]), lo[1] + u * (hi[1] - lo[1]), indexing="ij")
    _, idx = tree.query(np.stack([gx.ravel(), gy.ravel()], axis=1), k=k)
    med = 1.4826 * np.median(np.abs(r[idx.reshape(-1, k)]), axis=1).reshape(m, m, r.shape[1])
    for c in range(r.shape[1]):
        positive = med[..., c][med[..., c] > 0]
        med[..., c] = np.maximum(med[..., c], 1e-3 * float(np.median(positive)) if positive.size else 1e-12)
    # Bilinear interpolation at the samples.
    f = (xy - lo) / (hi - lo) * (m - 1)
    i0 = np.clip(np.floor(f).astype(np.int64), 0, m - 2)
    t = np.clip(f - i0, 0.0, 1.0)
    tx, ty = t[:, :1], t[:, 1:]
    ix, iy = i0[:, 0], i0[:, 1]
    out = ((1 - tx) * (1 - ty) * med[ix, iy] + tx * (1 - ty) * med[ix + 1, iy]
           + (1 - tx) * ty * med[ix, iy + 1] + tx * ty * med[ix + 1, iy + 1])
    return np.maximum(out, 1e-12)


def _robust_pass(xy: np.ndarray, dx: np.ndarray, dy: np.ndarray, span: float, degree: int, iterations: int,
                 cell: float, noise_span: float, tree: Any) -> dict[str, Any]:
    """The robust mean fits and the noise fits at one span; returns the fitted objects and weights."""
    n = len(xy)
    weights = np.ones(n)
    # The least-squares pilot only has to expose outliers: a coarser kd-tree (cheaper) is enough when
    # robustness iterations follow.
    pilot_cell = max(cell, _PILOT_CELL) if iterations > 0 else cell
    fx = loess_fit(xy, dx, span=span, degree=degree, cell=pilot_cell)
    fy = loess_fit(xy, dy, span=span, degree=degree, cell=pilot_cell)
    r = np.stack([dx - fx.outputs.fitted_values, dy - fy.outputs.fitted_values], axis=1)
    k_scale = int(noise_span * n)
    rho = np.zeros(n)
    for it in range(iterations):
        scale = _local_scale(xy, r, k_scale, tree)
        rho = np.hypot(r[:, 0] / scale[:, 0], r[:, 1] / scale[:, 1])
        weights = np.maximum(_bisquare(rho / ROBUST_CUTOFF), _WEIGHT_FLOOR)
        # Only the last fit is the result: the earlier ones just refine the weights (coarser kd-tree).
        it_cell = cell if it == iterations - 1 else pilot_cell
        fx = loess_fit(xy, dx, span=span, degree=degree, weights=weights, cell=it_cell)
        fy = loess_fit(xy, dy, span=span, degree=degree, weights=weights, cell=it_cell)
        r = np.stack([dx - fx.outputs.fitted_values, dy - fy.outputs.fitted_values], axis=1)
    if iterations > 0:
        scale = _local_scale(xy, r, k_scale, tree)
        rho = np.hypot(r[:, 0] / scale[:, 0], r[:, 1] / scale[:, 1])
    keep = np.where(rho < ROBUST_CUTOFF, 1.0, _WEIGHT_FLOOR)
    nx_fit, ny_fit, var_x, var_y = _noise_fits(xy, r[:, 0], r[:, 1], keep, fx, fy, n, cell, noise_span)
    return {"fx": fx, "fy": fy, "nx": nx_fit, "ny": ny_fit, "weights": weights, "var_x": var_x,
            "var_y": var_y, "n_outliers": int(np.sum(rho >= ROBUST_CUTOFF))}


def _noise_fits(xy: np.ndarray, rx: np.ndarray, ry: np.ndarray, keep: np.ndarray, fx: Any, fy: Any, n: int,
                cell: float, noise_span: float) -> tuple[Any, Any, np.ndarray, np.ndarray]:
    out = []
    for fit, r in ((fx, rx), (fy, ry)):
        delta = float(fit.outputs.one_delta)
        factor = n / delta if np.isfinite(delta) and 0 < delta <= n else 1.0
        nf = loess_fit(xy, r**2 * factor, span=noise_span, degree=1, weights=keep,
                       cell=max(cell, _NOISE_CELL))
        out.append(nf)
    floor = []
    for nf in out:
        fv = np.asarray(nf.outputs.fitted_values, float)
        positive = fv[fv > 0]
        tiny = 1e-6 * float(np.median(positive)) if positive.size else 1e-24
        floor.append(np.maximum(fv, max(tiny, 1e-24)))
    return out[0], out[1], floor[0], floor[1]


def _gcv(pass_: dict[str, Any], dx: np.ndarray, dy: np.ndarray, area_weights: np.ndarray) -> float:
    w = pass_["weights"] * area_weights
    score = 0.0
    for fit, z in ((pass_["fx"], dx), (pass_["fy"], dy)):
        r = z - fit.outputs.fitted_values
        n = len(z)
        tr = float(fit.outputs.trace_hat)
        # GCV = n * RSS / (n - tr L)^2, with the robustly weighted mean squared residual for RSS / n.
        score += n**2 * float(np.sum(w * r**2) / np.sum(w)) / max(n - tr, 1.0) ** 2
    return score


def _support_radius(q: int, n: int, plate_area_mm2: float) -> float:
    return math.sqrt(q / (math.pi * n / plate_area_mm2))


def _unstable_fraction(nodes: np.ndarray, xy: np.ndarray, weights: np.ndarray, span: float, degree: int,
                       tree: Any, plate_area_mm2: float, support_fraction: float) -> float:
    """Fraction of the well-surrounded nodes whose local fit at ``span`` fails the variance-inflation rule.

    Only nodes with at least half a local fit's samples within the support radius count (not the plate's rim,
    where a coarse grid has many nodes and every span leaves some unstable): instability there means gaps in
    clustered data.
    """
    n = len(xy)
    q = max(math.floor(span * n), _n_params(degree) + 1)
    count = np.asarray(tree.query_ball_point(nodes, _support_radius(q, n, plate_area_mm2), return_length=True))
    supported = count >= max(0.5 * q, support_fraction * q, _n_params(degree) + 1)
    if not supported.any():
        return 1.0
    _, kernel = _equivalent_kernel(nodes[supported], xy, weights, q, degree, tree)
    return float(np.mean(np.sum(kernel**2, axis=1) > _MAX_VARIANCE_INFLATION))


def fit_note(xy: np.ndarray, dx: np.ndarray, dy: np.ndarray, nodes: np.ndarray, plate_area_mm2: float, *,
             span: float | str, degree: int, iterations: int, cell: float, noise_span_factor: float,
             support_fraction: float, min_samples: int,
             auto_spans: Sequence[float] = AUTO_SPANS) -> dict[str, Any]:
    """Fit one note's fields at ``nodes`` (m, 2); see the module docstring for the method.

    Returns
    -------
    dict
        Arrays (m,) ``dx_mm, dy_mm, std_x_mm, std_y_mm, se_dx_mm, se_dy_mm`` (NaN where unsupported),
        ``n_samples`` (int, 0 where unsupported) and diagnostics ``span, n, n_outliers, gcv, reason``.
    """
    from scipy.spatial import cKDTree

    n = len(xy)
    m = len(nodes)
    nan = np.full(m, np.nan)
    empty = {"dx_mm": nan, "dy_mm": nan.copy(), "std_x_mm": nan.copy(), "std_y_mm": nan.copy(),
             "se_dx_mm": nan.copy(), "se_dy_mm": nan.copy(), "n_samples": np.zeros(m, dtype=np.int64),
             "span": None, "n": n, "n_outliers": 0, "gcv": None, "unstable_nodes": 0}
    if n < max(min_samples, _min_neighbours(degree)):
        return {**empty, "reason": f"only {n} usable samples (minimum {max(min_samples, _min_neighbours(degree))})"}
    min_span = _min_neighbours(degree) / n
    tree = cKDTree(xy)
    gcv_scores: dict[str, float] | None = None
    if span == "auto":
        candidates = [s for s in auto_spans if s * n >= _min_neighbours(degree)] or [min_span]
        # Pilot robustness weights at a middle candidate, then GCV of the weighted fit at each candidate.
        mid = candidates[len(candidates) // 2]
        pilot = _robust_pass(xy, dx, dy, mid, degree, 1, cell, min(1.0, noise_span_factor * mid), tree)
        w = pilot["weights"]
        # The model is judged over the plate, but balls gather on nodal lines: weight each sample's residual
        # by the area it stands for (~ squared distance to its 8th neighbour) so that the crowded lines,
        # where the drift is small, do not dictate the span.
        dist, _ = tree.query(xy, k=min(9, n))
        area = np.maximum(dist[:, -1] ** 2, 1e-12)
        area = np.minimum(area / np.median(area), 10.0)
        gcv_scores = {}
        rejected = {}
        # At most about 441 nodes for the stability check (it only estimates a fraction).
        probe = nodes[:: max(1, len(nodes) // 441)]
        stable_from = None
        for s in candidates:
            # GCV only sees the samples: a span whose local fits turn unstable at the grid nodes (in the gaps
            # of clustered data) would trade coverage for a better score. Skip those (unless all are); larger
            # spans are only more stable, so the check stops at the first span that passes.
            if stable_from is None:
                unstable = _unstable_fraction(probe, xy, w, s, degree, tree, plate_area_mm2, support_fraction)
                if unstable > _MAX_UNSTABLE_FRACTION and s != candidates[-1]:
                    rejected[f"{s:g}"] = round(unstable, 4)
                    continue
                stable_from = s
            fx = loess_fit(xy, dx, span=s, degree=degree, weights=w, cell=cell)
            fy = loess_fit(xy, dy, span=s, degree=degree, weights=w, cell=cell)
            gcv_scores[f"{s:g}"] = _gcv({"fx": fx, "fy": fy, "weights": w}, dx, dy, area)
        chosen = float(min(gcv_scores, key=gcv_scores.__getitem__))
        if rejected:
            gcv_scores["rejected_unstable"] = rejected  # type: ignore[assignment]
    else:
        chosen = float(span)
    used = min(1.0, max(chosen, min_span))
    noise_span = min(1.0, max(noise_span_factor * used, min_span))
    result = _robust_pass(xy, dx, dy, used, degree, iterations, cell, noise_span, tree)
    q = max(math.floor(used * n), _n_params(degree) + 1)
    count = np.asarray(tree.query_ball_point(nodes, _support_radius(q, n, plate_area_mm2), return_length=True),
                       dtype=np.int64)
    supported = count >= max(support_fraction * q, _n_params(degree) + 1)
    out = dict(empty)
    out.update(span=used, n_outliers=result["n_outliers"],
               gcv=gcv_scores, reason=None)
    if not supported.any():
        out["reason"] = "no grid node inside the samples' support"
        return out
    lo = xy.min(axis=0)
    hi = xy.max(axis=0)
    pts = np.clip(nodes[supported], lo, hi)
    values = {}
    for key, fit in (("dx_mm", result["fx"]), ("dy_mm", result["fy"])):
        values[key] = loess_predict(fit, pts)
    for key, fit in (("std_x_mm", result["nx"]), ("std_y_mm", result["ny"])):
        values[key] = np.sqrt(np.maximum(loess_predict(fit, pts), 0.0))
    idx, kernel = _equivalent_kernel(nodes[supported], xy, result["weights"], q, degree, tree)
    values["se_dx_mm"] = np.sqrt(np.sum(kernel**2 * result["var_x"][idx], axis=1))
    values["se_dy_mm"] = np.sqrt(np.sum(kernel**2 * result["var_y"][idx], axis=1))
    # Variance inflation: a node whose local fit is much noisier than a single sample (sum l^2 > 2) is an
    # extrapolation across a gap (e.g. between nodal lines where balls gathered), not a supported estimate.
    stable = np.sum(kernel**2, axis=1) <= _MAX_VARIANCE_INFLATION
    for key, v in values.items():
        arr = np.full(m, np.nan)
        arr[supported] = np.where(stable, v, np.nan)
        out[key] = arr
    out["unstable_nodes"] = int((~stable).sum())
    finite = np.isfinite(out["dx_mm"]) & np.isfinite(out["dy_mm"])
    for key in values:
        out[key][~finite] = np.nan
    out["n_samples"] = np.where(supported & finite, count, 0).astype(np.int64)
    return out


def _fit_note_job(args: tuple) -> tuple[int, dict[str, Any]]:
    note, xy, dx, dy, nodes, area, kwargs = args
    return note, fit_note(xy, dx, dy, nodes, area, **kwargs)


# ---------------------------------------------------------------------------------------------- estimator
class PlateFitter:
    """Fit a :class:`~chladni_models.plate_model.PlateModel` from displacement samples (scikit-learn style).

    ``__init__`` only stores the parameters; :meth:`fit` learns (attributes ending in ``_``) and returns
    ``self``; :meth:`to_model` and :meth:`predict` need a fitted estimator.

    Parameters
    ----------
    span : float or "auto"
        Fraction of a note's samples in each local fit (0 < span <= 1), or ``"auto"`` to choose it per note
        by generalised cross-validation among :data:`AUTO_SPANS`. Raised per note to the minimum that leaves
        20 neighbours in each local fit (10 for ``degree=1``).
    degree : int
        Local polynomial degree, 1 (linear) or 2 (quadratic).
    grid : int
        Nodes per axis of the output grid (covering the plate, edges included).
    iterations : int
        Robustness (bisquare) iterations; 0 gives a least-squares fit.
    noise_span_factor : float
        Span of the noise (squared-residual) fits relative to ``span``.
    support_fraction : float
        A node is unsupported when fewer than this fraction of a local fit's samples lie within the local
        fit's radius at mean density.
    min_samples : int
        Notes with fewer usable samples are not fitted (all nodes unsupported, with a warning).
    plate_size_mm : (float, float), optional
        Plate width and height in mm; default: from the samples' metadata (see :meth:`fit`).
    notes : DataFrame, optional
        Note table (:data:`chladni_models.notes.NOTE_COLUMNS`); default: from the samples' metadata, else
        the chromatic scale from C6 (52 notes, or more when the samples name more).
    jobs : int
        Worker processes for the notes.
    cell : float
        netlib kd-tree cell size (accuracy of the interpolated LOESS surface).
    progress : bool
        Show a progress bar (stderr) over the notes.

    Attributes
    ----------
    model_ : PlateModel
        The fitted model.
    spans_ : ndarray (n_notes,)
        Span used per note (NaN when the note was not fitted).
    counts_ : dict
        Rows read, dropped (``non_finite``, ``off_plate``) and used, and per-note sample counts.
    per_note_ : list of dict
        Per note: ``note, name, n_samples, span, n_outliers, supported_nodes, unstable_nodes`` (left
        unsupported by the variance-inflation rule), ``unfitted_reason``
        (and ``gcv`` scores per candidate span with ``span="auto"``).
    unfitted_notes_ : list of int
        Notes left without any supported node.
    """

    def __init__(self, span: float | str = 0.01, degree: int = 2, grid: int = 21, iterations: int = 2,
                 noise_span_factor: float = 2.0, support_fraction: float = 0.1, min_samples: int = 50,
                 plate_size_mm: tuple[float, float] | None = None, notes: pd.DataFrame | None = None,
                 jobs: int = 1, cell: float = 0.2, progress: bool = False) -> None:
        self.span = span
        self.degree = degree
        self.grid = grid
        self.iterations = iterations
        self.noise_span_factor = noise_span_factor
        self.support_fraction = support_fraction
        self.min_samples = min_samples
        self.plate_size_mm = plate_size_mm
        self.notes = notes
        self.jobs = jobs
        self.cell = cell
        self.progress = progress

    # ------------------------------------------------------------------ parameters
    def get_params(self) -> dict[str, Any]:
        """The constructor parameters (scikit-learn convention)."""
        return {k: getattr(self, k) for k in ("span", "degree", "grid", "iterations", "noise_span_factor",
                                             "support_fraction", "min_samples", "plate_size_mm", "notes",
                                             "jobs", "cell", "progress")}

    def _check_params(self) -> None:
        if isinstance(self.span, str):
            if self.span != "auto":
                raise InputError(None, f"span must be a fraction in (0, 1] or 'auto', got {self.span!r}")
        elif not (isinstance(self.span, int | float) and 0 < float(self.span) <= 1):
            raise InputError(None, f"span must be a fraction in (0, 1] or 'auto', got {self.span!r}")
        if self.degree not in (1, 2):
            raise InputError(None, f"degree must be 1 or 2, got {self.degree!r}")
        if not (isinstance(self.grid, int) and self.grid >= 2):
            raise InputError(None, f"grid must be an integer of at least 2, got {self.grid!r}")
        if not (isinstance(self.iterations, int) and 0 <= self.iterations <= 10):
            raise InputError(None, f"iterations must be 0-10, got {self.iterations!r}")
        if not (isinstance(self.jobs, int) and self.jobs >= 1):
            raise InputError(None, f"jobs must be a positive integer, got {self.jobs!r}")
        if not 0 < self.noise_span_factor <= 100:
            raise InputError(None, f"noise_span_factor must be positive, got {self.noise_span_factor!r}")

    def _fit_kwargs(self) -> dict[str, Any]:
        return {"span": self.span if self.span == "auto" else float(self.span), "degree": int(self.degree),
                "iterations": int(self.iterations), "cell": float(self.cell),
                "noise_span_factor": float(self.noise_span_factor),
                "support_fraction": float(self.support_fraction), "min_samples": int(self.min_samples)}

    # ------------------------------------------------------------------ fit
    def fit(self, samples: pd.DataFrame, metadata: Mapping[str, Any] | None = None, *,
            source: str | None = None, sources: Sequence[str | os.PathLike[str]] | None = None,
            upstream: Sequence[Mapping[str, Any]] | None = None,
            producer: str = "chladni_models.fitting.PlateFitter") -> PlateFitter:
        """Fit every note's fields.

        Parameters
        ----------
        samples : DataFrame
            Samples table with at least :data:`SAMPLE_COLUMNS` (mm; ``note`` 0-based int).
        metadata : mapping, optional
            The samples table's metadata (``plate``, ``notes``, ``provenance``); supplies the plate size
            and notes unless given to the constructor.
        source : str, optional
            File name used in error messages.
        sources, upstream : optional
            Input files (recorded with their sha256) and their provenance, for the model's provenance.
        producer : str
            Producer named in the model's provenance (the CLI passes ``"chladni fit"``).

        Returns
        -------
        self

        Raises
        ------
        InputError
            Missing columns, non-integer or unknown notes, unknown plate size, no usable sample.
        """
        self._check_params()
        metadata = dict(metadata or {})
        missing = [c for c in SAMPLE_COLUMNS if c not in samples.columns]
        if missing:
            raise InputError(source, f"samples table lacks column(s) {', '.join(missing)}")
        plate = self._plate_size(metadata, source)
        frame = samples.loc[:, list(SAMPLE_COLUMNS)]
        n_rows = len(frame)
        if n_rows == 0:
            raise InputError(source, "samples table is empty")
        if not (pd.api.types.is_numeric_dtype(frame["note"]) or frame["note"].isna().all()):
            raise InputError(source, "column note must hold whole 0-based note indices")
        note_values = pd.to_numeric(frame["note"], errors="coerce").to_numpy(float)
        note_ok = np.isfinite(note_values)
        if not np.all(note_values[note_ok] == np.round(note_values[note_ok])):
            raise InputError(source, "column note must hold whole 0-based note indices")
        note_idx = np.where(note_ok, note_values, -1).astype(np.int64)
        notes = self._notes_table(metadata, int(note_idx.max()) + 1, source)
        n_notes = len(notes)
        bad_note = note_ok & ((note_idx < 0) | (note_idx >= n_notes))
        if bad_note.any():
            raise InputError(source, f"unknown note {note_idx[bad_note][0]} (the note table has notes "
                                     f"0-{n_notes - 1})")
        values = {}
        for col in ("x_mm", "y_mm", "dx_mm", "dy_mm"):
            arr = pd.to_numeric(frame[col], errors="coerce").to_numpy(float)
            values[col] = arr
        finite = np.logical_and.reduce([note_ok, *(np.isfinite(v) for v in values.values())])
        w, h = plate
        on_plate = (values["x_mm"] >= 0) & (values["x_mm"] <= w) & (values["y_mm"] >= 0) & (values["y_mm"] <= h)
        keep = finite & on_plate
        counts: dict[str, Any] = {"rows": int(n_rows), "non_finite": int((~finite).sum()),
                                  "off_plate": int((finite & ~on_plate).sum()), "used": int(keep.sum())}
        if counts["non_finite"]:
            logger.warning("dropped %d sample(s) with NaN or infinite values", counts["non_finite"])
        if counts["off_plate"]:
            logger.warning("dropped %d sample(s) outside the %gx%g mm plate", counts["off_plate"], w, h)
        if counts["used"] == 0:
            raise InputError(source, f"no usable samples ({counts['non_finite']} non-finite, "
                                     f"{counts['off_plate']} off the plate of {n_rows})")
        self._check_frequencies(frame["frequency_hz"].to_numpy()[keep], note_idx[keep], notes, source)
        xs = np.linspace(0.0, w, self.grid)
        ys = np.linspace(0.0, h, self.grid)
        gx, gy = np.meshgrid(xs, ys)
        nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
        xy_all = np.stack([values["x_mm"][keep], values["y_mm"][keep]], axis=1)
        dx_all, dy_all, k_all = values["dx_mm"][keep], values["dy_mm"][keep], note_idx[keep]
        order = np.argsort(k_all, kind="stable")
        bounds = np.searchsorted(k_all[order], np.arange(n_notes + 1))
        kwargs = self._fit_kwargs()
        jobs_args = []
        for k in range(n_notes):
            sel = order[bounds[k]:bounds[k + 1]]
            jobs_args.append((k, xy_all[sel], dx_all[sel], dy_all[sel], nodes, w * h, kwargs))
        counts["per_note"] = [int(bounds[k + 1] - bounds[k]) for k in range(n_notes)]
        results = self._run_jobs(jobs_args)
        shape = (n_notes, self.grid, self.grid)
        arrays = {key: np.full(shape, np.nan) for key in ("dx_mm", "dy_mm", "std_x_mm", "std_y_mm",
                                                          "se_dx_mm", "se_dy_mm")}
        support = np.zeros(shape, dtype=np.int64)
        per_note = []
        spans = np.full(n_notes, np.nan)
        unfitted = []
        partial: list[str] = []
        unfitted_text: list[str] = []
        for k in range(n_notes):
            res = results[k]
            for key in arrays:
                arrays[key][k] = res[key].reshape(self.grid, self.grid)
            support[k] = res["n_samples"].reshape(self.grid, self.grid)
            name = str(notes["name"].iloc[k])
            n_supported = int((support[k] > 0).sum())
            if res["span"] is not None:
                spans[k] = res["span"]
            reason = res.get("reason")
            if n_supported == 0:
                unfitted.append(k)
                unfitted_text.append(f"note {k} ({name}) not fitted ({reason or 'no supported node'})")
            elif n_supported < support[k].size:
                partial.append(f"{name} {support[k].size - n_supported}")
            entry = {"note": k, "name": name, "n_samples": int(res["n"]),
                     "span": None if res["span"] is None else float(res["span"]),
                     "n_outliers": int(res["n_outliers"]), "supported_nodes": n_supported,
                     "unstable_nodes": int(res.get("unstable_nodes", 0)),
                     "unfitted_reason": reason if n_supported == 0 else None}
            if res.get("gcv"):
                entry["gcv"] = res["gcv"]
            per_note.append(entry)
        if unfitted_text:
            logger.warning("%d note(s) left unsupported (NaN, n_samples 0): %s", len(unfitted_text),
                           "; ".join(unfitted_text))
        if partial:
            logger.warning("%d note(s) have grid nodes outside the samples' support, left unsupported (NaN, "
                           "n_samples 0) of %d per note: %s", len(partial), self.grid**2, ", ".join(partial))
        params = {k: v for k, v in self.get_params().items() if k not in ("notes", "progress", "jobs")}
        params.update(plate_size_mm=list(plate), engine=_engine_version(),
                      method="robust 2-D LOESS (netlib via scikit-misc, least squares with bisquare "
                             "robustness weights shared by dx and dy, local noise scale); noise field: "
                             "degree-1 LOESS of delta-corrected squared residuals; se: equivalent kernel",
                      robust_cutoff=ROBUST_CUTOFF,
                      span_selection=("per note by generalised cross-validation (GCV) over "
                                      f"{list(AUTO_SPANS)}" if self.span == "auto" else "fixed"),
                      spans_used=[None if not np.isfinite(s) else float(s) for s in spans],
                      counts={k: v for k, v in counts.items()},
                      unfitted_notes=[int(k) for k in unfitted])
        prov = make_provenance(producer, params, sources=list(sources or []),
                               upstream=list(upstream) if upstream else None)
        self.model_ = PlateModel(xs, ys, arrays["dx_mm"], arrays["dy_mm"], arrays["std_x_mm"],
                                 arrays["std_y_mm"], n_samples=support, se_dx_mm=arrays["se_dx_mm"],
                                 se_dy_mm=arrays["se_dy_mm"], notes=notes, plate_size_mm=plate,
                                 provenance=prov)
        self.spans_ = spans
        self.counts_ = counts
        self.per_note_ = per_note
        self.unfitted_notes_ = unfitted
        return self

    def _run_jobs(self, jobs_args: list[tuple]) -> dict[int, dict[str, Any]]:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs_args), desc="fit notes", unit="note", disable=not self.progress or None,
                   leave=False)
        results: dict[int, dict[str, Any]] = {}
        try:
            if self.jobs <= 1 or len(jobs_args) <= 1:
                for a in jobs_args:
                    k, res = _fit_note_job(a)
                    results[k] = res
                    bar.update()
            else:
                # fork is fast; spawn is safe when torch (whose threads do not survive a fork) is loaded.
                methods = multiprocessing.get_all_start_methods()
                use_fork = "fork" in methods and "torch" not in sys.modules
                ctx = multiprocessing.get_context("fork" if use_fork else "spawn")
                # Largest notes first so the workers finish together.
                ordered = sorted(jobs_args, key=lambda a: -len(a[1]))
                with ProcessPoolExecutor(max_workers=min(self.jobs, len(jobs_args)), mp_context=ctx) as pool:
                    for k, res in pool.map(_fit_note_job, ordered, chunksize=1):
                        results[k] = res
                        bar.update()
        finally:
            bar.close()
        return results

    def _plate_size(self, metadata: Mapping[str, Any], source: str | None) -> tuple[float, float]:
        if self.plate_size_mm is not None:
            size = self.plate_size_mm
            if np.isscalar(size):
                size = (size, size)
            w, h = (float(v) for v in size)
        else:
            plate = metadata.get("plate")
            if not plate:
                raise InputError(source, "plate size unknown: the samples carry no plate metadata "
                                         "(give --plate-size-mm)")
            try:
                w, h = float(plate["width_mm"]), float(plate["height_mm"])
            except (KeyError, TypeError, ValueError):
                raise InputError(source, f"samples metadata has an invalid plate entry {plate!r}") from None
        if not (np.isfinite(w) and np.isfinite(h) and w > 0 and h > 0):
            raise InputError(source, f"plate size must be positive, got {w}x{h} mm")
        return (w, h)

    def _notes_table(self, metadata: Mapping[str, Any], needed: int, source: str | None) -> pd.DataFrame:
        if self.notes is not None:
            notes = pd.DataFrame(self.notes)
        elif metadata.get("notes"):
            notes = pd.DataFrame(metadata["notes"])
        else:
            return chromatic_notes(max(DEFAULT_N_NOTES, 1))
        missing = [c for c in NOTE_COLUMNS if c not in notes.columns]
        if missing:
            raise InputError(source, f"note table lacks {', '.join(missing)}")
        notes = notes[NOTE_COLUMNS].sort_values("note").reset_index(drop=True)
        if not np.array_equal(notes["note"].to_numpy(), np.arange(len(notes))):
            raise InputError(source, "note table must number its notes 0..n-1")
        for col in ("frequency_hz", "amplitude", "duration_ms"):
            notes[col] = pd.to_numeric(notes[col], errors="coerce").astype(float)
        return notes

    @staticmethod
    def _check_frequencies(freq: np.ndarray, notes_idx: np.ndarray, notes: pd.DataFrame,
                           source: str | None) -> None:
        f = pd.to_numeric(pd.Series(freq), errors="coerce").to_numpy(float)
        table = notes["frequency_hz"].to_numpy(float)[notes_idx]
        ok = np.isfinite(f) & np.isfinite(table)
        bad = ok & (np.abs(f - table) > 0.01 * table)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(source, f"note {int(notes_idx[i])} has frequency_hz {f[i]:g} in the samples but "
                                     f"{table[i]:g} in the note table (wrong note table?)")

    # ------------------------------------------------------------------ use
    def _check_fitted(self) -> None:
        if not hasattr(self, "model_"):
            raise NotFittedError("this PlateFitter is not fitted yet: call fit(samples) first")

    def to_model(self) -> PlateModel:
        """The fitted plate model (a copy)."""
        self._check_fitted()
        return self.model_.copy()

    def predict(self, note: Any, xy_mm: Any) -> np.ndarray:
        """Fitted mean displacement at ``xy_mm`` (..., 2), mm, bilinear between the grid nodes.

        NaN off the plate and near unsupported nodes (see :meth:`PlateModel.displacement`).
        """
        self._check_fitted()
        return self.model_.displacement(note, xy_mm)

    def predict_noise(self, note: Any, xy_mm: Any) -> np.ndarray:
        """Fitted per-axis noise std at ``xy_mm`` (..., 2), mm."""
        self._check_fitted()
        return self.model_.noise_std(note, xy_mm)


def _engine_version() -> str:
    try:
        from importlib.metadata import version

        return f"scikit-misc {version('scikit-misc')}"
    except Exception:  # pragma: no cover - metadata missing
        return "scikit-misc"
