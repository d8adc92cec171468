"""Robust 2-D LOESS of one note's displacement samples: the scikit-misc engine and the per-note fit.

:class:`chladni_models.fitting.fitter.PlateFitter` checks and pools the samples, runs :func:`fit_note` once per note
(in worker processes) and assembles the plate model; this module is the numerical method.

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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from chladni_models.core.tables import PLATE_FIELDS

__all__ = [
    "AUTO_SPANS",
    "ROBUST_CUTOFF",
    "FitSettings",
    "NoteFit",
    "engine_version",
    "fit_note",
    "loess_fit",
    "loess_predict",
    "skmisc_points",
]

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


class FitSettings(NamedTuple):
    """How one note is fitted; each setting is the :class:`~chladni_models.fitting.fitter.PlateFitter` parameter of
    the same name (``span`` a fraction or ``"auto"``)."""

    span: float | str
    degree: int
    iterations: int
    cell: float
    noise_span_factor: float
    support_fraction: float
    min_samples: int


@dataclass
class NoteFit:
    """One note's fit at the grid nodes (:func:`fit_note`).

    Attributes
    ----------
    fields : dict of str to array (m,)
        The plate model's fields (:data:`chladni_models.core.tables.PLATE_FIELDS`), NaN where unsupported.
    n_samples : int array (m,)
        Support of each node, 0 where unsupported.
    n : int
        The note's usable samples.
    span : float or None
        The span used (None when the note was not fitted).
    n_outliers, unstable_nodes : int
        Samples rejected by the robustness weights; nodes left unsupported by the variance-inflation rule.
    gcv : dict or None
        GCV score per candidate span (``span="auto"``), with ``rejected_unstable`` spans when any.
    reason : str or None
        Why the note has no supported node, when it has none.
    """

    fields: dict[str, np.ndarray]
    n_samples: np.ndarray
    n: int
    span: float | None = None
    n_outliers: int = 0
    unstable_nodes: int = 0
    gcv: dict[str, Any] | None = None
    reason: str | None = None


class _RobustPass(NamedTuple):
    """The robust mean fits and the noise fits of one note at one span (:func:`_robust_pass`)."""

    fx: Any
    fy: Any
    noise_x: Any
    noise_y: Any
    weights: np.ndarray
    var_x: np.ndarray
    var_y: np.ndarray
    n_outliers: int


# ---------------------------------------------------------------------------------------------- LOESS engine
def skmisc_points(xy: np.ndarray) -> np.ndarray:
    """Lay out 2-D points (n, 2) the way scikit-misc 0.5.3's ``loess`` reads them.

    scikit-misc 0.5.3 reads a 2-D ``x`` column by column (Fortran order) although it is C-ordered, so a plain
    ``(n, 2)`` array is silently scrambled (even ``z = x + 2 y`` is fitted wrongly). Passing the transposed
    data reshaped to ``(n, 2)`` makes the column-major read see the right points. Used for fitting and for
    prediction points alike; ``tests/fitting/test_fitting.py`` checks that the workaround is still right.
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
                 cell: float, noise_span: float, tree: Any) -> _RobustPass:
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
    return _RobustPass(fx, fy, nx_fit, ny_fit, weights, var_x, var_y, int(np.sum(rho >= ROBUST_CUTOFF)))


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


def _gcv(fx: Any, fy: Any, weights: np.ndarray, dx: np.ndarray, dy: np.ndarray, area_weights: np.ndarray) -> float:
    w = weights * area_weights
    score = 0.0
    for fit, z in ((fx, dx), (fy, dy)):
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


def fit_note(xy: np.ndarray, dx: np.ndarray, dy: np.ndarray, nodes: np.ndarray, plate_area_mm2: float,
             settings: FitSettings, *, auto_spans: Sequence[float] = AUTO_SPANS) -> NoteFit:
    """Fit one note's fields at ``nodes`` (m, 2) from its samples at ``xy`` (n, 2) moved by ``dx, dy`` (n,), mm;
    see the module docstring for the method."""
    from scipy.spatial import cKDTree

    span, degree, iterations, cell, noise_span_factor, support_fraction, min_samples = settings
    n = len(xy)
    m = len(nodes)
    out = NoteFit({name: np.full(m, np.nan) for name in PLATE_FIELDS}, np.zeros(m, dtype=np.int64), n)
    if n < max(min_samples, _min_neighbours(degree)):
        out.reason = f"only {n} usable samples (minimum {max(min_samples, _min_neighbours(degree))})"
        return out
    min_span = _min_neighbours(degree) / n
    tree = cKDTree(xy)
    gcv_scores: dict[str, float] | None = None
    if span == "auto":
        candidates = [s for s in auto_spans if s * n >= _min_neighbours(degree)] or [min_span]
        # Pilot robustness weights at a middle candidate, then GCV of the weighted fit at each candidate.
        mid = candidates[len(candidates) // 2]
        pilot = _robust_pass(xy, dx, dy, mid, degree, 1, cell, min(1.0, noise_span_factor * mid), tree)
        w = pilot.weights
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
            gcv_scores[f"{s:g}"] = _gcv(fx, fy, w, dx, dy, area)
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
    out.span, out.n_outliers, out.gcv = used, result.n_outliers, gcv_scores
    if not supported.any():
        out.reason = "no grid node inside the samples' support"
        return out
    lo = xy.min(axis=0)
    hi = xy.max(axis=0)
    pts = np.clip(nodes[supported], lo, hi)
    values = {}
    for key, fit in (("dx_mm", result.fx), ("dy_mm", result.fy)):
        values[key] = loess_predict(fit, pts)
    for key, fit in (("std_x_mm", result.noise_x), ("std_y_mm", result.noise_y)):
        values[key] = np.sqrt(np.maximum(loess_predict(fit, pts), 0.0))
    idx, kernel = _equivalent_kernel(nodes[supported], xy, result.weights, q, degree, tree)
    values["se_dx_mm"] = np.sqrt(np.sum(kernel**2 * result.var_x[idx], axis=1))
    values["se_dy_mm"] = np.sqrt(np.sum(kernel**2 * result.var_y[idx], axis=1))
    # Variance inflation: a node whose local fit is much noisier than a single sample (sum l^2 > 2) is an
    # extrapolation across a gap (e.g. between nodal lines where balls gathered), not a supported estimate.
    stable = np.sum(kernel**2, axis=1) <= _MAX_VARIANCE_INFLATION
    for key, v in values.items():
        arr = np.full(m, np.nan)
        arr[supported] = np.where(stable, v, np.nan)
        out.fields[key] = arr
    out.unstable_nodes = int((~stable).sum())
    finite = np.isfinite(out.fields["dx_mm"]) & np.isfinite(out.fields["dy_mm"])
    for key in values:
        out.fields[key][~finite] = np.nan
    out.n_samples = np.where(supported & finite, count, 0).astype(np.int64)
    return out


def engine_version() -> str:
    """The LOESS engine and its version, as the provenance of a fit records it (``"scikit-misc 0.5.3"``)."""
    try:
        from importlib.metadata import version

        return f"scikit-misc {version('scikit-misc')}"
    except Exception:  # pragma: no cover - metadata missing
        return "scikit-misc"
