"""Ball geometry: locating balls by the shape of their image (ring, filled disc, dark disc), not its brightness.

The appearance of a ball is its mean radial profile in the band-passed image, learnt from the recording by
the calibration step (:func:`learn_profile`): a bright ring with a darker centre, a filled disc, or (with
``dark``) a dark disc are all just profiles. Each candidate is then located by fitting that profile along
rays: the band-pass is sampled on ``N_RAYS`` rays from the current centre, each ray's profile is matched to
the learnt one with its own amplitude and offset (``p(r) = a T(r - s) + b``, linearised), which gives the
radial shift ``s`` of the ball's edge on that ray whatever the brightness of the ring there, and the shifts
are fitted by ``s = dR + dx cos(theta) + dy sin(theta)``, a circle fit, robustly (rays that see a
neighbour or a gap in a shadowed ring are dropped). An uneven, turning brightness of the ring changes the
amplitudes ``a`` of the rays but not where their edge is, which is what moves an intensity centroid.

It is the idea of trackpy's ``refine_brightfield_ring`` (a circle fitted to edge points found on rays),
with the edge found by matching the learnt profile instead of a threshold crossing (sub-pixel, any
polarity and shape), robust weights, and vectorised over the balls of a frame.

The fit's ray amplitudes, its correlation with the profile (``score``) and its radius tell a ball from a dust
speck or a scratch (:mod:`.geometry` finds the candidates and applies these tests).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = []

#: Radial step of a learnt profile, px.
PROFILE_STEP_PX = 0.25

#: Rays on which a ball's edge is located.
N_RAYS = 24


def blob_sigma(diameter_px: float) -> float:
    """Standard deviation (px) of the Gaussian that turns a ball's image (a ring included) into one peak (the
    candidate map before a profile is learnt).

    A thin ring of radius ``rho`` blurred by a Gaussian of ``sigma`` peaks at its centre when
    ``sigma > rho / sqrt(2)``; a ring of the balls' radius 0.35-0.45 diameters needs about 0.3 diameters,
    while two touching balls (one diameter apart) still give two peaks.
    """
    return 0.3 * diameter_px


def profile_radii(diameter_px: float) -> np.ndarray:
    """Radii (px) at which a profile is sampled: 0 to a radius and a half plus 2 px."""
    r_max = 0.75 * diameter_px + 2.0
    return np.arange(0.0, r_max + 1e-9, PROFILE_STEP_PX)


def learn_profile(patches: np.ndarray, cx: np.ndarray, cy: np.ndarray, diameter_px: float) -> np.ndarray:
    """The balls' mean radial profile from band-passed patches around them.

    Parameters
    ----------
    patches : array (n, 2B+1, 2B+1)
        Band-passed image around each ball, centred on an integer pixel.
    cx, cy : arrays (n,)
        Sub-pixel centre of each ball relative to the patch centre, px.
    diameter_px : float
        Nominal ball diameter.

    Returns
    -------
    array (len(profile_radii(diameter_px)),)
        Median over the balls of their azimuthal means, normalised to a maximum of 1 (band-pass units
        otherwise), at :func:`profile_radii`.
    """
    radii = profile_radii(diameter_px)
    n, side, _ = patches.shape
    half = side // 2
    k = np.arange(side) - half
    dx = k[None, None, :] - cx[:, None, None]
    dy = k[None, :, None] - cy[:, None, None]
    r = np.sqrt(dx * dx + dy * dy)
    bins = np.round(r / PROFILE_STEP_PX).astype(np.int64)
    nb = len(radii)
    ok = bins < nb
    # Pixels are binned at a quarter pixel: a ball's azimuthal mean over pixels that fall in each bin.
    flat = (np.arange(n)[:, None, None] * nb + bins)[ok]
    sums = np.bincount(flat, weights=patches[ok].astype(np.float64), minlength=n * nb).reshape(n, nb)
    counts = np.bincount(flat, minlength=n * nb).reshape(n, nb)
    per_ball = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    # A bin that no ball's pixels fall in (the centre of a ball centred between pixels) is filled below.
    seen = np.isfinite(per_ball).any(axis=0)
    profile = np.full(nb, np.nan)
    profile[seen] = np.nanmedian(per_ball[:, seen], axis=0)
    # The innermost bins hold few pixels: fill gaps from their neighbours and smooth lightly.
    good = np.isfinite(profile)
    profile = np.interp(radii, radii[good], profile[good])
    kernel = np.array([0.25, 0.5, 0.25])
    padded = np.concatenate([[profile[1]], profile, [profile[-1]]])
    profile = np.convolve(padded, kernel, mode="valid")
    return profile / max(float(profile.max()), 1e-12)


def profile_shape(profile: np.ndarray, diameter_px: float) -> dict[str, float | bool]:
    """Where the ball's image is.

    Returns ``peak_px`` (radius of the brightest part), ``edge_px`` (the steepest fall beyond it: the outer
    edge of a ring or of a disc), ``width_px`` (of the bright part, from its inner half maximum to the edge)
    and ``ring`` (the centre darker than 0.6 of the peak).
    """
    radii = profile_radii(diameter_px)
    top = int(np.argmax(profile))
    peak = float(profile[top])
    slope = np.gradient(profile, radii)
    steep = top + int(np.argmin(slope[top:]))
    edge = float(radii[steep])
    inside = np.flatnonzero(profile[:top + 1] < 0.5 * peak)
    inner = float(radii[inside[-1]]) if len(inside) else 0.0
    return {"peak_px": float(radii[top]), "edge_px": edge, "width_px": edge - inner,
            "ring": bool(profile[0] < 0.6 * peak)}


class RingRefiner:
    """Sub-pixel centres by matching the learnt profile along rays (vectorised over the balls of a frame)."""

    #: Largest total move of a centre from its candidate pixel, px (the patches carry this margin).
    SHIFT = 2

    def __init__(self, profile: np.ndarray, diameter_px: float, iterations: int = 4, rays: int = N_RAYS,
                 tolerance_px: float = 0.005) -> None:
        self.diameter_px = float(diameter_px)
        self.radii = profile_radii(diameter_px)
        self.profile = np.asarray(profile, float)
        shape = profile_shape(self.profile, diameter_px)
        self.shape = shape
        self.iterations = iterations
        self.tolerance_px = tolerance_px
        edge = float(shape["edge_px"])
        # The rays reach just beyond the outer edge (a touching neighbour's ring starts there) and start
        # inside the bright part (a ring) or half-way in (a disc), where a shift moves the profile.
        r_hi = edge + 1.0
        r_lo = max(0.5, float(shape["peak_px"]) - float(shape["width_px"]) - 0.5) if shape["ring"] \
            else max(0.5, 0.45 * edge)
        self.r = np.arange(r_lo, r_hi + 1e-9, 0.5)
        self.r_all = np.arange(0.0, r_hi + 1e-9, 0.5)
        theta = np.arange(rays) * (2 * math.pi / rays)
        self.cos, self.sin = np.cos(theta), np.sin(theta)
        t = np.interp(self.r, self.radii, self.profile)
        dt = np.interp(self.r, self.radii, np.gradient(self.profile, self.radii))
        # p = a T + c T' + b per ray, with c = -a s: one pseudo-inverse serves every ray of every ball.
        design = np.column_stack([t, dt, np.ones_like(t)])
        self.pinv = np.linalg.pinv(design)  # (3, J)
        self.pinv_t = np.ascontiguousarray(self.pinv.T)
        self.design = design
        self.gram = design.T @ design  # a fit's squared norm is coef' gram coef
        # The circle fit's basis (3, K): 1, cos, sin of each ray, and its products (K, 9) for the normal equations.
        self.basis = np.stack([np.ones(rays), self.cos, self.sin])
        self.basis_products = (self.basis[:, None, :] * self.basis[None, :, :]).reshape(9, rays).T
        self.t_all = np.interp(self.r_all, self.radii, self.profile)
        self.edge_px = edge
        self.m = math.ceil(r_hi) + 1
        self._offset_cache: dict[tuple[int, float, float], tuple[np.ndarray, np.ndarray]] = {}

    @property
    def big_half(self) -> int:
        """Half-size of the patches :meth:`refine_patches` takes."""
        return self.m + self.SHIFT + 1

    def _sample(self, patches: np.ndarray, cx: np.ndarray, cy: np.ndarray, r: np.ndarray,
                rows: np.ndarray | None = None) -> np.ndarray:
        """Bilinear samples (m, N_RAYS, len(r)) of the patches on rays from (cx, cy) (patch-centre offsets, px) of
        the balls ``rows`` (default: all of them)."""
        import cv2

        n, side, _ = patches.shape
        half = side // 2
        ux, uy = self._offsets(r)
        x = np.clip((half + cx.astype(np.float32))[:, None, None] + ux[None], 0, side - 1.001)
        y = np.clip((half + cy.astype(np.float32))[:, None, None] + uy[None], 0, side - 1.001)
        # The patches stacked into one image, each ball's rows offset by its index: OpenCV's remap (exact,
        # float bilinear weights) samples them all at once, faster than a numpy gather (docs/recording-format.md,
        # "Ring-imaged balls"). The clip above keeps every sample inside its own patch.
        m, k, j = x.shape
        ids = np.arange(n) if rows is None else np.asarray(rows)
        # remap takes images of fewer than 32,767 rows (SHRT_MAX), the source and the map alike: a frame with more
        # balls than that allows is sampled in chunks of balls, each of its own patches (the same samples).
        chunk = (32_766 // max(side, k))
        if n <= chunk and m <= chunk:
            y += (ids.astype(np.float32) * side)[:, None, None]
            out = cv2.remap(patches.reshape(n * side, side), x.reshape(m * k, j), y.reshape(m * k, j),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            return out.reshape(m, k, j)
        out = np.empty((m, k, j), np.float32)
        for a in range(0, m, chunk):
            sel = ids[a:a + chunk]
            yy = y[a:a + chunk] + (np.arange(len(sel), dtype=np.float32) * side)[:, None, None]
            out[a:a + chunk] = cv2.remap(np.ascontiguousarray(patches[sel]).reshape(len(sel) * side, side),
                                         x[a:a + chunk].reshape(-1, j), yy.reshape(-1, j), cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REPLICATE).reshape(len(sel), k, j)
        return out

    def _offsets(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray sample offsets (N_RAYS, len(r)) from a centre, px (float32, cached per radii)."""
        key = (len(r), float(r[0]), float(r[-1]))
        cached = self._offset_cache.get(key)
        if cached is None:
            cached = ((self.cos[:, None] * r[None, :]).astype(np.float32),
                      (self.sin[:, None] * r[None, :]).astype(np.float32))
            self._offset_cache[key] = cached
        return cached

    def refine_patches(self, patches: np.ndarray, cx: np.ndarray | None = None,
                       cy: np.ndarray | None = None, *, score: bool = True) -> dict[str, np.ndarray]:
        """Fit the profile to band-passed patches (n, 2B+1, 2B+1), ``B = big_half``.

        Parameters
        ----------
        patches : array
            Band-passed image around each candidate, centred on its integer pixel.
        cx, cy : arrays (n,), optional
            Starting centres relative to the patch centre, px (default 0).
        score : bool
            Compute ``score`` (else NaN: a first stage whose result is refined again need not).

        Returns
        -------
        dict of arrays (n,)
            ``dx, dy`` (centre relative to the patch centre, px), ``radius`` (fitted edge radius, px),
            ``amplitude`` (median ray amplitude, band-pass units per unit of profile), ``score`` (correlation of
            the image with the profile around the final centre, -1 to 1), ``rays`` (share of rays used).
        """
        n = len(patches)
        patches = np.ascontiguousarray(patches, dtype=np.float32)
        cx = np.zeros(n) if cx is None else np.asarray(cx, float).copy()
        cy = np.zeros(n) if cy is None else np.asarray(cy, float).copy()
        d_r = np.zeros(n)
        used = np.zeros(n)
        amp = np.zeros(n)
        j = len(self.r)
        # Balls whose centre has settled leave the iterations (most do after two).
        active = np.arange(n)
        for _ in range(self.iterations):
            if not len(active):
                break
            # In double precision: the residual below is a difference of two sums of squares.
            rays = self._sample(patches, cx[active], cy[active], self.r, active).astype(np.float64)  # (m, K, J)
            coef = rays @ self.pinv_t  # (m, K, 3): a, c, b
            a = coef[..., 0]
            # The residual of each ray's least-squares fit: what the fit (a projection) leaves of the ray.
            flat_rays, flat_coef = rays.reshape(-1, j), coef.reshape(-1, 3)
            resid = np.sqrt(np.maximum(np.einsum("ij,ij->i", flat_rays, flat_rays)
                                       - np.einsum("ij,ij->i", flat_coef @ self.gram, flat_coef), 0.0) / j
                            ).reshape(a.shape)
            a_med = _row_median(np.maximum(a, 0))[:, None]
            with np.errstate(invalid="ignore", divide="ignore"):
                shift = -coef[..., 1] / a
            # A ray is used where it holds a clear piece of the ball: a third of the median amplitude, a
            # modest shift and a residual not far above the ball's typical one (else a neighbour or a gap).
            ok = (a > 0.33 * a_med) & (np.abs(shift) < 1.5) & (resid <= 2.5 * _row_median(resid)[:, None] + 1e-6)
            w = np.where(ok, np.minimum(a, 2 * a_med) ** 2, 0.0)
            shift = np.where(ok, shift, 0.0)
            sol = self._circle(shift, w)
            # One robust round: drop rays whose shift is far from the fitted circle.
            e = shift - sol @ self.basis
            mad = np.sqrt((w * e * e).sum(1, keepdims=True) / np.maximum(w.sum(1, keepdims=True), 1e-12))
            w = np.where(np.abs(e) <= np.maximum(2.5 * mad, 0.15), w, 0.0)
            sol = self._circle(shift, w)
            step = np.clip(sol[:, 1:], -1.0, 1.0)
            cx[active] = np.clip(cx[active] + step[:, 0], -self.SHIFT, self.SHIFT)
            cy[active] = np.clip(cy[active] + step[:, 1], -self.SHIFT, self.SHIFT)
            d_r[active] = sol[:, 0]
            used[active] = (w > 0).mean(axis=1)
            amp[active] = a_med[:, 0]
            active = active[np.abs(step).max(axis=1) >= self.tolerance_px]
        if score:
            full = self._sample(patches, cx, cy, self.r_all).mean(axis=1)  # azimuthal mean (n, J_all)
            t = self.t_all - self.t_all.mean()
            f = full - full.mean(axis=1, keepdims=True)
            corr = (f @ t) / (np.sqrt((f * f).sum(1) * (t * t).sum()) + 1e-12)
        else:
            corr = np.full(n, np.nan)
        return {"dx": cx, "dy": cy, "radius": self.edge_px + d_r, "amplitude": amp, "score": corr,
                "rays": used}

    def _circle(self, shift: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Weighted least squares of ``shift = dR + dx cos + dy sin`` per ball: (n, 3) of dR, dx, dy."""
        n = len(w)
        # The normal equations' entries are weighted sums of the products of the basis rows: one product each.
        ata = (w @ self.basis_products).reshape(n, 3, 3)
        atb = (w * shift) @ self.basis.T
        bad = (w > 0).sum(1) < 6
        ata[bad] = np.eye(3)
        atb[bad] = 0.0
        ata += np.eye(3)[None] * (1e-9 * ata[:, :1, :1] + 1e-12)
        return np.linalg.solve(ata, atb[..., None])[..., 0]


def _row_median(x: np.ndarray) -> np.ndarray:
    """Median of each row of a 2-D array (``np.median(x, axis=1)`` without its overhead; no NaN expected)."""
    k = x.shape[1]
    lo, hi = (k - 1) // 2, k // 2
    part = np.partition(x, (lo, hi), axis=1)
    return 0.5 * (part[:, lo] + part[:, hi])
