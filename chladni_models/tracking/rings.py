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

__all__ = ["PROFILE_STEP_PX", "RingRefiner", "blob_sigma", "learn_profile", "profile_shape"]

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
        self.design = design
        self.t_all = np.interp(self.r_all, self.radii, self.profile)
        self.edge_px = edge
        self.m = math.ceil(r_hi) + 1

    @property
    def big_half(self) -> int:
        """Half-size of the patches :meth:`refine_patches` takes."""
        return self.m + self.SHIFT + 1

    def _sample(self, patches: np.ndarray, cx: np.ndarray, cy: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Bilinear samples (n, N_RAYS, len(r)) of the patches on rays from (cx, cy) (patch-centre offsets)."""
        n, side, _ = patches.shape
        half = side // 2
        ux = (self.cos[:, None] * r[None, :]).astype(np.float32)
        uy = (self.sin[:, None] * r[None, :]).astype(np.float32)
        x = np.clip((half + cx.astype(np.float32))[:, None, None] + ux[None], 0, side - 1.001)
        y = np.clip((half + cy.astype(np.float32))[:, None, None] + uy[None], 0, side - 1.001)
        x0 = x.astype(np.int32)  # floor: x >= 0
        y0 = y.astype(np.int32)
        fx = x - x0
        fy = y - y0
        # The four neighbours in one gather: patch offset of the ball + row-major offset of the pixel.
        base = (np.arange(n, dtype=np.int64) * side * side)[:, None, None] + y0 * side + x0
        v = patches.reshape(-1)[base[..., None] + np.array([0, 1, side, side + 1])]
        return ((v[..., 0] * (1 - fx) + v[..., 1] * fx) * (1 - fy) + (v[..., 2] * (1 - fx) + v[..., 3] * fx) * fy)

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
        patches = patches.astype(np.float32, copy=False)
        cx = np.zeros(n) if cx is None else np.asarray(cx, float).copy()
        cy = np.zeros(n) if cy is None else np.asarray(cy, float).copy()
        c, s_ = self.cos[None, :], self.sin[None, :]
        d_r = np.zeros(n)
        used = np.zeros(n)
        amp = np.zeros(n)
        # Balls whose centre has settled leave the iterations (most do after two).
        active = np.arange(n)
        for _ in range(self.iterations):
            if not len(active):
                break
            rays = self._sample(patches[active], cx[active], cy[active], self.r)  # (m, K, J)
            coef = rays @ self.pinv.T  # (m, K, 3): a, c, b
            a = coef[..., 0]
            fit = coef @ self.design.T
            resid = np.sqrt(((rays - fit) ** 2).mean(axis=2))
            a_med = np.median(np.maximum(a, 0), axis=1, keepdims=True)
            with np.errstate(invalid="ignore", divide="ignore"):
                shift = -coef[..., 1] / a
            # A ray is used where it holds a clear piece of the ball: a third of the median amplitude, a
            # modest shift and a residual not far above the ball's typical one (else a neighbour or a gap).
            ok = (a > 0.33 * a_med) & (np.abs(shift) < 1.5) & (resid <= 2.5 * np.median(resid, axis=1,
                                                                                       keepdims=True) + 1e-6)
            w = np.where(ok, np.minimum(a, 2 * a_med) ** 2, 0.0)
            shift = np.where(ok, shift, 0.0)
            sol = self._circle(shift, w, c, s_)
            # One robust round: drop rays whose shift is far from the fitted circle.
            e = shift - (sol[:, :1] + sol[:, 1:2] * c + sol[:, 2:3] * s_)
            mad = np.sqrt((w * e * e).sum(1, keepdims=True) / np.maximum(w.sum(1, keepdims=True), 1e-12))
            w = np.where(np.abs(e) <= np.maximum(2.5 * mad, 0.15), w, 0.0)
            sol = self._circle(shift, w, c, s_)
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

    @staticmethod
    def _circle(shift: np.ndarray, w: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Weighted least squares of ``shift = dR + dx cos + dy sin`` per ball: (n, 3) of dR, dx, dy."""
        basis = np.stack([np.ones_like(c[0]), c[0], s[0]])  # (3, K)
        wb = w[:, None, :] * basis[None]  # (n, 3, K)
        ata = wb @ basis.T  # (n, 3, 3)
        atb = (wb * shift[:, None, :]).sum(2)
        bad = (w > 0).sum(1) < 6
        ata[bad] = np.eye(3)
        atb[bad] = 0.0
        ata += np.eye(3)[None] * (1e-9 * ata[:, :1, :1] + 1e-12)
        return np.linalg.solve(ata, atb[..., None])[..., 0]
