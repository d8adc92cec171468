"""A synthetic camera: what the lab's camera sees of solder balls on the plate, with known truth.

:class:`SyntheticCamera` draws one 8-bit grey frame of balls at given plate positions (mm). It owns the scene
that does not move: the plate's corners in the frame (a slight perspective tilt), the plate's texture, the
illumination and, in the realistic look, dust specks. Two looks (:data:`DEFAULT_LOOK` is the realistic one):

``"clean"``
    The project's original renderer: anti-aliased, sphere-shaded filled discs on a grey plate.
``"realistic"``
    What the lab's camera shows (``docs/recording-format.md`` has the statistics it is calibrated to, measured
    on ``../shared/real_footage``): balls image as bright rings with a darker centre; the ring's brightness is
    uneven around it (one-sided) and the uneven side turns as the ball rolls; balls inside clusters are
    shadowed by their neighbours (dimmer, partial rings); dust specks as bright as a dim ball that never move;
    a dark plate with texture and an illumination gradient. ``polarity="dark"`` draws dark balls on a bright
    plate instead.

Both add shot and read noise and motion blur (sub-exposure positions). The looks' options are
:class:`~.look.CameraLook` (:mod:`.look`); packed and touching balls, and the dense-cluster frames of the
tracker's acceptance, are :mod:`.clusters`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import fields, replace
from typing import Any

import numpy as np

from chladni_models.recordings.homography import homography, mm_to_px
from chladni_models.recordings.look import (
    DEFAULT_LOOK,
    LOOKS,
    POLARITIES,
    CameraLook,
    _clean_background,
    _plate_mask,
    _smooth_noise,
    _unit_hash,
)

__all__ = ["SyntheticCamera"]

logger = logging.getLogger(__name__)

















class SyntheticCamera:
    """Draws frames of solder balls on the plate, as the lab's camera would see them.

    Parameters
    ----------
    plate_size_mm : (float, float)
        Plate width and height, mm.
    frame_px : int
        Frame width and height, pixels.
    particle_diameter_mm : float
        Nominal ball diameter, mm (a ball drawn without its own diameter has this one).
    look : str
        ``"realistic"`` or ``"clean"`` (:data:`LOOKS`).
    corners_px : ndarray, shape (4, 2), optional
        The plate's corners TL, TR, BR, BL in the frame, pixels; default: the plate centred on ``plate_fill`` of
        the frame with its corners moved at random by up to ``tilt`` of the frame.
    seed : int
        Seed of the static scene (corners, texture, light, dust) and of the balls' looks.
    rng : numpy.random.Generator, optional
        Draw the static scene from this generator instead of ``seed`` (``synth_recording`` shares one generator
        so that a clean recording is the same as before the camera existed).
    **look_options
        Fields of :class:`CameraLook` (``dust=20``, ``polarity="dark"``, ...).

    Attributes
    ----------
    corners_px : ndarray, shape (4, 2)
        The plate's corners TL, TR, BR, BL, pixels.
    px_per_mm : float
        Mean scale of the plate's edges, pixels per mm.
    homography_px_to_mm : ndarray, shape (3, 3)
    dust_xy_mm, dust_xy_px : ndarray, shape (D, 2)
        Dust specks' centres on the plate (mm) and in the frame (px); empty in the clean look.
    dust_diameter_px : ndarray, shape (D,)
    """

    def __init__(self, *, plate_size_mm: tuple[float, float], frame_px: int, particle_diameter_mm: float,
                 look: str = DEFAULT_LOOK, corners_px: np.ndarray | None = None, seed: int = 0,
                 rng: np.random.Generator | None = None, **look_options: Any) -> None:
        if look not in LOOKS:
            raise ValueError(f"look must be one of {', '.join(LOOKS)}, got {look!r}")
        names = {f.name for f in fields(CameraLook)}
        unknown = sorted(set(look_options) - names)
        if unknown:
            raise TypeError(f"unknown look options: {', '.join(unknown)}")
        self.options = replace(CameraLook(), **look_options)
        if self.options.polarity not in POLARITIES:
            raise ValueError(f"polarity must be bright or dark, got {self.options.polarity!r}")
        if not (isinstance(frame_px, (int, np.integer)) and frame_px >= 16):
            raise ValueError(f"frame_px must be an integer of 16 or more, got {frame_px!r}")
        if not particle_diameter_mm > 0:
            raise ValueError(f"particle_diameter_mm must be positive, got {particle_diameter_mm!r}")
        self.look = look
        self.seed = int(seed)
        self.size = int(frame_px)
        self.plate_size_mm = (float(plate_size_mm[0]), float(plate_size_mm[1]))
        self.particle_diameter_mm = float(particle_diameter_mm)
        gen = rng if rng is not None else np.random.default_rng(self.seed)
        o = self.options
        size = self.size
        if corners_px is None:
            half = o.plate_fill * size / 2
            c = (size - 1) / 2
            base = np.array([[c - half, c - half], [c + half, c - half], [c + half, c + half],
                             [c - half, c + half]])
            corners = base + gen.uniform(-1, 1, (4, 2)) * o.tilt * size
        else:
            corners = np.asarray(corners_px, float).reshape(4, 2)
        self.corners_px = corners
        self.homography_px_to_mm = homography(corners, self.plate_size_mm)
        w_mm, h_mm = self.plate_size_mm
        self.px_per_mm = float(np.mean([np.linalg.norm(corners[1] - corners[0]) / w_mm,
                                        np.linalg.norm(corners[3] - corners[0]) / h_mm]))
        if look == "clean":
            self._reflectance, illum = _clean_background(size, corners, gen)
            self._illum = illum * 255.0
            self.dust_xy_mm = np.empty((0, 2))
            self.dust_diameter_px = np.empty(0)
            self.dust_level = np.empty(0)
        else:
            # The realistic scene comes from its own generator: its extra draws leave `gen` as a clean one
            # would have left it.
            self._build_realistic(corners, np.random.default_rng([self.seed, 0x5EED]))
        self.dust_xy_px = mm_to_px(self.homography_px_to_mm, self.dust_xy_mm).reshape(-1, 2)
        self.max_radius_px = (self.particle_diameter_mm * (1 + 4 * o.diameter_spread) / 2 * self.px_per_mm
                              * 1.1)
        self._bank = gen.standard_normal((6, size, size)).astype(np.float32)
        # Rolling state of the realistic look: the angle of each ball's uneven side, by ball id.
        self._roll_angle: dict[int, float] = {}

    # ------------------------------------------------------------------ the static scene of the realistic look
    def _build_realistic(self, corners: np.ndarray, gen: np.random.Generator) -> None:
        o = self.options
        size = self.size
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
        inside = _plate_mask(size, corners)
        # Texture on two scales (grain of the polished silicon and slow blotches), relative.
        texture = 1.0 + o.texture * (0.6 * _smooth_noise(gen, (size, size), 0.8)
                                     + 0.8 * _smooth_noise(gen, (size, size), 0.05 * size))
        c = (size - 1) / 2
        r = np.hypot(xx - c, yy - c) / (size / 2)
        g = gen.normal(0, 1, 2)
        g = g / (np.hypot(*g) + 1e-12)
        illum = 1.0 - o.vignetting * r**2 / 2
        ramp = np.clip(1.0 + o.gradient * (g[0] * (xx - c) + g[1] * (yy - c)) / size, 0.2, None)
        if o.polarity == "bright":
            plate = o.plate_level * texture * ramp
            mount = 0.5 * o.plate_level * (1 + 0.1 * _smooth_noise(gen, (size, size), 3.0))
        else:
            plate = 0.62 * texture * (1 + 0.2 * (ramp - 1))
            mount = 0.3 * (1 + 0.1 * _smooth_noise(gen, (size, size), 3.0))
        self._reflectance = (inside * plate + (1 - inside) * mount).astype(np.float32)
        self._illum = (np.clip(illum, 0.2, None) * 255.0).astype(np.float32)
        # Dust: specks stuck to the plate, drawn at render time from fixed positions.
        w_mm, h_mm = self.plate_size_mm
        margin = 1.0
        self.dust_xy_mm = np.column_stack([gen.uniform(margin, w_mm - margin, o.dust),
                                           gen.uniform(margin, h_mm - margin, o.dust)])
        self.dust_diameter_px = gen.uniform(*o.dust_size_mm, o.dust) * self.px_per_mm
        self.dust_level = gen.uniform(*o.dust_level, o.dust)

    # ------------------------------------------------------------------ drawing
    def render(self, xy_mm: np.ndarray, *, rng: np.random.Generator, previous_xy_mm: np.ndarray | None = None,
               exposure_xy_mm: np.ndarray | None = None, diameter_mm: np.ndarray | None = None,
               brightness: np.ndarray | None = None, ids: np.ndarray | None = None) -> np.ndarray:
        """One frame of balls.

        Parameters
        ----------
        xy_mm : ndarray, shape (P, 2)
            Ball centres on the plate at the end of the frame's exposure, mm.
        rng : numpy.random.Generator
            Source of the frame's noise.
        previous_xy_mm : ndarray, shape (P, 2), optional
            The balls' centres one frame earlier, mm: each ball moves in a straight line from there during the
            frame interval (motion blur over the last ``exposure`` of it), and its ring's uneven side turns by
            the distance rolled over the circumference. Without it the balls are still.
        exposure_xy_mm : ndarray, shape (P, S, 2), optional
            The balls' centres at ``S`` sub-exposures instead (overrides the straight line; ``xy_mm`` still
            gives the roll with ``previous_xy_mm``).
        diameter_mm : ndarray, shape (P,), optional
            Ball diameters, mm (default: the nominal one).
        brightness : ndarray, shape (P,), optional
            Relative ball brightness (default 1).
        ids : ndarray of int, shape (P,), optional
            Ball identities: a ball's looks and roll follow its id from frame to frame (default: its row).

        Returns
        -------
        ndarray of uint8, shape (frame_px, frame_px)
        """
        xy_mm = np.asarray(xy_mm, float).reshape(-1, 2)
        n = len(xy_mm)
        if exposure_xy_mm is not None:
            sub_mm = np.asarray(exposure_xy_mm, float).reshape(n, -1, 2)
        elif previous_xy_mm is not None:
            prev = np.asarray(previous_xy_mm, float).reshape(n, 2)
            s = max(1, int(self.options.exposure_samples))
            t = 1.0 - self.options.exposure * (1.0 - (np.arange(s) + 0.5) / s)
            sub_mm = prev[:, None, :] + t[None, :, None] * (xy_mm - prev)[:, None, :]
        else:
            sub_mm = xy_mm[:, None, :]
        diam = (np.full(n, self.particle_diameter_mm) if diameter_mm is None
                else np.asarray(diameter_mm, float).reshape(n))
        bright = np.ones(n) if brightness is None else np.asarray(brightness, float).reshape(n)
        if n:
            sub_px = mm_to_px(self.homography_px_to_mm, sub_mm.reshape(-1, 2)).reshape(sub_mm.shape)
        else:
            sub_px = np.empty((0, 1, 2))
        radius_px = diam / 2 * self.px_per_mm
        if self.look == "clean":
            image = self._draw_clean(sub_px, radius_px, bright)
        else:
            ids_arr = np.arange(n) if ids is None else np.asarray(ids, np.int64).reshape(n)
            angle = self._roll(ids_arr, xy_mm, previous_xy_mm, diam)
            image = self._draw_realistic(sub_px, radius_px, bright, ids_arr, angle, xy_mm, diam)
            if self.options.blur_px > 0:
                import cv2

                image = cv2.GaussianBlur(image, (0, 0), self.options.blur_px)
        return self._expose(image, rng)

    def _expose(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Light, shot and read noise, quantisation: uint8 (size, size)."""
        o = self.options
        signal = image * self._illum
        sigma = np.sqrt(o.read_noise_dn**2 + o.shot_noise_gain * signal)
        noise = self._bank[rng.integers(len(self._bank))]
        if rng.random() < 0.5:
            noise = noise[::-1]
        if rng.random() < 0.5:
            noise = noise[:, ::-1]
        return np.clip(signal + sigma * noise + 0.5, 0, 255).astype(np.uint8)

    def _patches(self, sub_px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Pixel grids around each ball: (px, py) int (P, k, k) broadcastable, float copies, patch half-size."""
        centre = sub_px.mean(axis=1)
        spread = float(np.abs(sub_px - centre[:, None, :]).max()) if sub_px.shape[1] > 1 else 0.0
        half = math.ceil(self.max_radius_px + spread + 1.5)
        k = np.arange(-half, half + 1, dtype=np.int32)
        ic = np.round(centre).astype(np.int32)
        px = ic[:, 0, None, None] + k[None, None, :]
        py = ic[:, 1, None, None] + k[None, :, None]
        return px, py, px.astype(np.float32), py.astype(np.float32), half

    def _composite(self, image: np.ndarray, px: np.ndarray, py: np.ndarray, cover: np.ndarray,
                   value: np.ndarray) -> None:
        """Lay balls over the scene in place: ``image = (1 - cover) * image + value`` on each patch."""
        size = self.size
        px_b = np.broadcast_to(px, cover.shape)
        py_b = np.broadcast_to(py, cover.shape)
        ok = (px_b >= 0) & (px_b < size) & (py_b >= 0) & (py_b < size) & (cover > 0)
        flat = (py_b * size + px_b)[ok]
        base = image.ravel()[flat]
        delta = value[ok] - cover[ok] * base
        image += np.bincount(flat, weights=delta, minlength=size * size).reshape(size, size).astype(np.float32)

    def _draw_clean(self, xy_px: np.ndarray, radius_px: np.ndarray, bright: np.ndarray) -> np.ndarray:
        image = self._reflectance.copy()
        if not len(xy_px):
            return image
        px, py, pxf, pyf, _ = self._patches(xy_px)
        cover = np.zeros((len(xy_px), px.shape[2], px.shape[2]), np.float32)
        shade = np.zeros_like(cover)
        r = radius_px[:, None, None].astype(np.float32)
        inv_r2 = 1.0 / (r * r)
        for s in range(xy_px.shape[1]):
            dx = pxf - xy_px[:, s, 0, None, None].astype(np.float32)
            dy = pyf - xy_px[:, s, 1, None, None].astype(np.float32)
            d2 = dx * dx + dy * dy
            c = np.clip(r - np.sqrt(d2) + 0.5, 0.0, 1.0)
            rho2 = np.minimum(d2 * inv_r2, 1.0)
            # Sphere shading plus the ring light's highlight at the top of the ball.
            value = 0.55 + 0.25 * np.sqrt(1.0 - rho2) + 0.35 * np.exp(rho2 * -12.5)
            cover += c
            shade += c * value
        n_sub = xy_px.shape[1]
        if n_sub > 1:
            cover /= n_sub
            shade /= n_sub
        self._composite(image, px, py, cover, shade * bright[:, None, None].astype(np.float32))
        return image

    # ------------------------------------------------------------------ realistic look
    def _roll(self, ids: np.ndarray, xy_mm: np.ndarray, previous_xy_mm: np.ndarray | None,
              diam: np.ndarray) -> np.ndarray:
        """Angle of each ball's uneven side, rad: a fixed start per ball, turned by rolled distance / circumference."""
        start = 2 * np.pi * _unit_hash(ids, self.seed, 1)
        angle = np.array([self._roll_angle.get(int(i), s) for i, s in zip(ids, start, strict=False)], float)
        if previous_xy_mm is not None:
            rolled = np.hypot(*(xy_mm - np.asarray(previous_xy_mm, float).reshape(-1, 2)).T)
            # Half the balls turn one way: the sense depends on how the uneven patch sits on the sphere.
            sense = np.where(_unit_hash(ids, self.seed, 2) < 0.5, -1.0, 1.0)
            angle = np.mod(angle + sense * 2 * np.pi * self.options.roll_turns * rolled / (np.pi * diam),
                           2 * np.pi)
        self._roll_angle.update(zip(ids.tolist(), angle.tolist(), strict=False))
        return angle

    def ball_looks(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        """The fixed looks of balls by id: ``brightness`` (relative ring peak) and ``uneven`` (one-sided variation)."""
        o = self.options
        ids = np.asarray(ids, np.int64)
        u1, u2 = _unit_hash(ids, self.seed, 3), _unit_hash(ids, self.seed, 4)
        # Log-normal spread of the rings' brightness (Box-Muller from two hashes).
        z = np.sqrt(-2 * np.log(np.clip(u1, 1e-12, 1))) * np.cos(2 * np.pi * u2)
        brightness = np.exp(o.brightness_spread * z - o.brightness_spread**2 / 2)
        # One-sided variation: Rayleigh (a first harmonic with Gaussian components) of mean `uneven_mean`.
        scale = o.uneven_mean / math.sqrt(math.pi / 2)
        uneven = np.minimum(scale * np.sqrt(-2 * np.log(np.clip(1 - _unit_hash(ids, self.seed, 5), 1e-12, 1))),
                            o.uneven_max)
        return {"brightness": brightness, "uneven": uneven}

    def light(self, xy_mm: np.ndarray, diameter_mm: np.ndarray | float | None = None,
              n_angles: int = 32) -> np.ndarray:
        """Share of the ring light that reaches each ball around its ring, after its neighbours' shadows.

        Parameters
        ----------
        xy_mm : ndarray, shape (P, 2)
        diameter_mm : ndarray, shape (P,), or float, optional
        n_angles : int
            Angles around the ring at which the light is given.

        Returns
        -------
        ndarray, shape (P, n_angles)
            1: unshadowed; the mean over the angles is how lit the ball is (``shadowed`` in the truth tracks when
            below 0.75).
        """
        xy = np.asarray(xy_mm, float).reshape(-1, 2)
        d = np.broadcast_to(np.asarray(self.particle_diameter_mm if diameter_mm is None else diameter_mm, float),
                            (len(xy),))
        theta = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
        ang, weight = self._neighbours(xy, d)
        return self._light_at(theta[None, :], ang, weight)

    def _neighbours(self, xy: np.ndarray, d: np.ndarray, k: int = 6) -> tuple[np.ndarray, np.ndarray]:
        """Directions (P, k) rad, and shadow weights (P, k) of each ball's nearest neighbours."""
        from scipy.spatial import cKDTree

        n = len(xy)
        if n < 2 or self.options.shadow <= 0:
            return np.zeros((n, 1)), np.zeros((n, 1))
        kk = min(k + 1, n)
        # A neighbour at contact casts the full shadow; it fades out by 2 diameters, so none further is looked up
        # (a missing neighbour, distance inf, gets weight 0 as one at 2 diameters does).
        dist, idx = cKDTree(xy).query(xy, kk, distance_upper_bound=2.0 * float(d.max()))
        dist, idx = dist[:, 1:], np.minimum(idx[:, 1:], n - 1)
        vec = xy[idx] - xy[:, None, :]
        ang = np.arctan2(vec[..., 1], vec[..., 0])
        dd = d[:, None]
        weight = self.options.shadow * np.clip((2.0 * dd - dist) / dd, 0.0, 1.0)
        return ang, weight

    @staticmethod
    def _light_at(theta: np.ndarray, ang: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Light at angles ``theta`` (broadcast against (P, ...)) given neighbours (P, k)."""
        out = np.ones(np.broadcast_shapes(theta.shape, ang.shape[:1] + (1,) * (theta.ndim - 1)))
        extra = (1,) * (theta.ndim - 1)
        # Only the balls with a neighbour near enough to shade them: the others stay at exactly 1 (most balls of a
        # spread-out plate; a factor 1 - 0 * facing**2 is exactly 1, so this changes no value).
        shaded = np.flatnonzero((weight > 0).any(axis=1))
        if not len(shaded):
            return out
        th = theta if theta.shape[0] == 1 else theta[shaded]
        part = out[shaded]
        for j in range(ang.shape[1]):
            w = weight[shaded, j]
            if not (w > 0).any():
                continue
            a = ang[shaded, j].reshape((-1, *extra))
            facing = np.maximum(np.cos(th - a), 0.0)
            part = part * (1.0 - w.reshape((-1, *extra)) * facing**2)
        out[shaded] = part
        return out

    def _draw_realistic(self, xy_px: np.ndarray, radius_px: np.ndarray, bright: np.ndarray, ids: np.ndarray,
                        angle: np.ndarray, xy_mm: np.ndarray, diam: np.ndarray) -> np.ndarray:
        o = self.options
        image = self._reflectance.copy()
        self._draw_dust(image)
        if not len(xy_px):
            return image
        looks = self.ball_looks(ids)
        peak = (o.ring_level * looks["brightness"] * bright).astype(np.float32)[:, None, None]
        uneven = looks["uneven"].astype(np.float32)[:, None, None]
        phase = angle.astype(np.float32)[:, None, None]
        n_ang, weight = self._neighbours(xy_mm, diam)
        px, py, pxf, pyf, _ = self._patches(xy_px)
        shape = (len(xy_px), px.shape[2], px.shape[2])
        # What depends on the angle about the ball (its uneven side, its neighbours' shadows) is computed once
        # about the exposure's mean centre; the sub-exposures move only the radial profile (motion blur).
        centre = xy_px.mean(axis=1).astype(np.float32)
        dxc = pxf - centre[:, 0, None, None]
        dyc = pyf - centre[:, 1, None, None]
        dc = np.maximum(np.sqrt(dxc * dxc + dyc * dyc), np.float32(1e-6))
        n_bins = 64
        bins = np.linspace(-np.pi, np.pi, n_bins, endpoint=False) + np.pi / n_bins
        light = self._light_at(bins[None, :], n_ang, weight).astype(np.float32)  # (P, n_bins)
        index = ((np.arctan2(dyc, dxc) + np.pi) * (n_bins / (2 * np.pi))).astype(np.int64) % n_bins
        lit = np.take_along_axis(light, index.reshape(len(xy_px), -1), axis=1).reshape(shape)
        cos_p, sin_p = np.cos(phase), np.sin(phase)
        around = (1.0 + uneven * (dxc * cos_p + dyc * sin_p) / dc) * lit
        dim_centre = np.float32(o.centre_level) * light.mean(axis=1)[:, None, None]
        cover = np.zeros(shape, np.float32)
        shade = np.zeros(shape, np.float32)
        r = radius_px[:, None, None].astype(np.float32)
        ring_r = np.float32(o.ring_radius) * r
        inv_w2 = 1.0 / (2 * (np.float32(o.ring_width) * r) ** 2)
        for s in range(xy_px.shape[1]):
            dx = pxf - xy_px[:, s, 0, None, None].astype(np.float32)
            dy = pyf - xy_px[:, s, 1, None, None].astype(np.float32)
            d = np.sqrt(dx * dx + dy * dy)
            c = np.clip(r - d + 0.5, 0.0, 1.0)
            ring = np.exp(-((d - ring_r) ** 2) * inv_w2)
            # The centre reflects the dark surroundings above the plate; it dims with the ball's light too.
            value = peak * (dim_centre * (1 - ring) + ring * around)
            cover += c
            shade += c * value
        n_sub = xy_px.shape[1]
        if n_sub > 1:
            cover /= n_sub
            shade /= n_sub
        if o.polarity == "dark":
            # Dark balls: a dark disc whose ring highlight is faint against the bright plate.
            shade = cover * 0.06 + 0.15 * shade
        self._composite(image, px, py, cover, shade)
        return image

    def _draw_dust(self, image: np.ndarray) -> None:
        o = self.options
        if not len(self.dust_xy_px):
            return
        px, py, pxf, pyf, _ = self._patches(self.dust_xy_px[:, None, :])
        dx = pxf - self.dust_xy_px[:, 0, None, None].astype(np.float32)
        dy = pyf - self.dust_xy_px[:, 1, None, None].astype(np.float32)
        rad = (self.dust_diameter_px / 2)[:, None, None].astype(np.float32)
        cover = np.clip(rad - np.sqrt(dx * dx + dy * dy) + 0.5, 0.0, 1.0)
        level = o.ring_level * self.dust_level if o.polarity == "bright" else 0.1 + 0 * self.dust_level
        self._composite(image, px, py, cover, cover * level[:, None, None].astype(np.float32))




