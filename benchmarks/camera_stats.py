"""Appearance statistics of ring-imaged balls: the numbers the synthetic camera's realistic look is calibrated to.

Measures, on the shared real footage (``../shared/real_footage/assembly_experiment.gif``) or on a synthetic
recording drawn by ``chladni synth-recording`` (the same code, so the two columns of the table in
``docs/recording-format.md`` compare like with like):

1. the frames as grey levels (mean of R, G, B), repeats of the previous frame dropped; the presentation overlays
   masked (coloured pixels: the cyan
   outline, the arrows, dilated by 2 px; the logo and the speed lie outside the plate) and the plate region
   (the columns whose mean over all frames is not black);
2. candidate balls (frames with 1.6 times the median count, the ones with the field's arrows drawn over the
   plate, left out): the background (a 15 px median filter) is subtracted, the rest smoothed by a Gaussian of a
   quarter of a diameter (a ring becomes one blob) and its local maxima (in a window of 0.8 diameters) kept
   when above 4 times the noise and 20 % of the 90th percentile of the maxima;
3. each ball seen with no other candidate within 2.2 diameters (in two consecutive frames of every four) is
   fitted, by least squares on its 1.3-diameter patch (3 x 3 sub-samples per pixel), with the model
   ``b + A (g(r - R, s) (1 + u cos t + v sin t) + c0 g(r, s))`` (``g`` a unit Gaussian): centre, background
   ``b``, ring peak ``A``, ring radius ``R`` and width ``s``, the one-sided variation ``hypot(u, v)`` and its
   angle ``atan2(v, u)``, a centre term ``c0``; fits with a residual above 25 % of the peak or a centre off the
   patch are dropped;
4. the diameter: close pairs (two candidates within 1.6 ring diameters, no third within 1.5 diameters) fitted
   as two rings of a shared radius and width; touching balls are the closest pairs, one diameter apart: the
   median of the distances from their 5th percentile to a tenth of a diameter above it;
5. the radial profile (mean over angles, background subtracted, in 0.25 px bins) about the fitted centres:
   centre / peak and peak radius;
6. the roll: the same isolated ball in two consecutive frames (nearest centre within a diameter, moved 0.05-0.6
   diameters): the change of the uneven side's angle against the distance rolled over the circumference;
7. dust: the median over all frames (balls move, dust does not), local maxima of it brighter than the plate by a
   quarter of the balls' median peak that are seen in 90 % of the frames; their size (pixels above half the
   speck's peak) and peak relative to the balls' median ring peak;
8. the plate: the median image with balls and dust removed; its level, the texture (standard deviation of a
   high-pass of a single frame's plate pixels, over the level), the gradient (the range of a plane fitted to the
   plate's median level, over the level);
9. shadowing: the blob height of balls with 3 or more candidates within 1.3 diameters, over the isolated
   balls' (those balls cannot be fitted alone); touching: the share of balls with a neighbour within 1.15
   diameters (both with the first guess of the diameter).

Run: ``.venv/bin/python benchmarks/camera_stats.py [PATH]`` (PATH: the GIF, default the shared one, or a
synthetic recording folder); ``--json OUT`` writes the numbers.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np

REAL_GIF = Path(__file__).resolve().parents[2] / "shared" / "real_footage" / "assembly_experiment.gif"


def load_gif(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Grey frames (N, H, W) float32 and the mask of usable pixels (N, H, W) bool (overlays and off-plate out)."""
    import cv2
    from PIL import Image, ImageSequence

    rgb = np.array([np.array(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(path))])
    # The GIF repeats frames (a still ball in a repeat says nothing about the camera): keep the first of each run.
    fresh = np.ones(len(rgb), bool)
    fresh[1:] = np.any(rgb[1:] != rgb[:-1], axis=(1, 2, 3))
    rgb = rgb[fresh]
    grey = rgb.astype(np.float32).mean(axis=3)
    colour = (rgb.max(axis=3).astype(np.int16) - rgb.min(axis=3)) > 25
    kernel = np.ones((5, 5), np.uint8)
    overlay = np.array([cv2.dilate(c.astype(np.uint8), kernel) > 0 for c in colour])
    cols = np.where(grey.mean(axis=(0, 1)) > 8)[0]
    # The plate: the widest run of non-black columns (the logo and the speed sit apart from it).
    runs = np.split(cols, np.where(np.diff(cols) > 1)[0] + 1)
    plate = max(runs, key=len)
    inside = np.zeros(grey.shape[1:], bool)
    inside[:, plate[0] + 3:plate[-1] - 3] = True
    return grey, ~overlay & inside[None]


def load_recording(folder: Path, max_frames: int = 140) -> tuple[np.ndarray, np.ndarray]:
    """Grey frames of a synthetic recording (its first ``max_frames``) and the plate mask."""
    import cv2

    from chladni_models.recordings.folder import open_recording

    rec = open_recording(folder)
    frames = np.array([f for _, f in rec.frames.iter_frames(0, min(max_frames, rec.frames.n_frames))
                       if f is not None], np.float32)
    mask = np.zeros(frames.shape[1:], np.uint8)
    cv2.fillConvexPoly(mask, np.round(rec.corners_px).astype(np.int32), 1)
    mask = cv2.erode(mask, np.ones((9, 9), np.uint8)) > 0
    return frames, np.broadcast_to(mask, frames.shape)


def candidates(frame: np.ndarray, mask: np.ndarray, diameter_px: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Blob maxima (K, 2) x, y px, their heights (K,) above the background, and the frame's noise (DN)."""
    import cv2
    from scipy import ndimage

    bg = cv2.medianBlur(np.clip(frame, 0, 255).astype(np.uint8), 15).astype(np.float32)
    sig = np.where(mask, frame - bg, 0)
    # GIF quantisation leaves most plate pixels equal to their median: the noise has a floor of 1 DN.
    noise = max(1.0, 1.4826 * float(np.median(np.abs(sig[mask] - np.median(sig[mask])))))
    smooth = cv2.GaussianBlur(sig, (0, 0), diameter_px / 4)
    # A window under a diameter keeps touching balls apart (their rings' blobs are a diameter apart).
    size = max(3, int(0.8 * diameter_px) | 1)
    peak = (smooth == ndimage.maximum_filter(smooth, size)) & mask
    ys, xs = np.nonzero(peak & (smooth > 4 * noise))
    heights = smooth[ys, xs]
    if len(heights) > 1:
        # Balls stand far above the texture's maxima (a gap of 3-10x); a fixed share of the bright ones keeps
        # the dim, shadowed balls of a cluster (an Otsu split would cut them off with the texture).
        keep = heights > 0.2 * np.percentile(heights, 90)
        xs, ys, heights = xs[keep], ys[keep], heights[keep]
    return np.column_stack([xs, ys]).astype(float), heights, noise


def _ring_model(p: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    x0, y0, b, a, r0, s, u, v, c0 = p
    dx, dy = x - x0, y - y0
    r = np.hypot(dx, dy)
    t = np.arctan2(dy, dx)
    s = abs(s) + 1e-3
    ring = np.exp(-0.5 * ((r - r0) / s) ** 2) * (1 + u * np.cos(t) + v * np.sin(t))
    centre = c0 * np.exp(-0.5 * (r / s) ** 2)
    return b + a * (ring + centre)


def _patch(frame: np.ndarray, centre: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The (2 half + 1)^2 patch about ``centre``, its 3 x 3 sub-sample grids x, y (k, k, 3, 3); None off the frame."""
    ix, iy = round(centre[0]), round(centre[1])
    if iy - half < 0 or ix - half < 0 or iy + half >= frame.shape[0] or ix + half >= frame.shape[1]:
        return None
    patch = frame[iy - half:iy + half + 1, ix - half:ix + half + 1].astype(float)
    k = np.arange(-half, half + 1, dtype=float)
    sub = (np.arange(3) - 1) / 3.0
    gx = (k[None, :, None, None] + sub[None, None, None, :]) + ix
    gy = (k[:, None, None, None] + sub[None, None, :, None]) + iy
    gx, gy = np.broadcast_arrays(gx, gy)
    return patch, gx, gy


def fit_ring(frame: np.ndarray, xy: np.ndarray, diameter_px: float) -> dict[str, float] | None:
    """Least-squares ring fit of one ball (see the module's step 3); None when it fails."""
    from scipy.optimize import least_squares

    half = math.ceil(0.65 * diameter_px + 1)
    grid = _patch(frame, xy, half)
    if grid is None:
        return None
    patch, gx, gy = grid

    def resid(p: np.ndarray) -> np.ndarray:
        return (_ring_model(p, gx, gy).mean(axis=(2, 3)) - patch).ravel()

    b0 = float(np.percentile(patch, 20))
    a0 = float(patch.max() - b0)
    p0 = np.array([xy[0], xy[1], b0, a0, 0.33 * diameter_px, 0.12 * diameter_px, 0.0, 0.0, 0.1])
    try:
        sol = least_squares(resid, p0, method="lm", max_nfev=100)
    except ValueError:
        return None
    x0, y0, b, a, r0, s, u, v, c0 = sol.x
    rms = float(np.sqrt(np.mean(sol.fun**2)))
    if not (a > 0 and 0 < r0 < 0.7 * diameter_px and np.hypot(x0 - xy[0], y0 - xy[1]) < half / 2
            and rms < 0.25 * a):
        return None
    if np.hypot(u, v) > 1:
        return None
    return {"x": x0, "y": y0, "background": b, "peak": a, "ring_radius_px": r0, "ring_sigma_px": abs(s),
            "uneven": float(np.hypot(u, v)), "uneven_angle": float(math.atan2(v, u)), "centre_term": c0,
            "rms": rms}


def fit_pair(frame: np.ndarray, a: np.ndarray, b: np.ndarray, ring_radius_px: float, ring_sigma_px: float
             ) -> float | None:
    """Centre distance (px) of two rings fitted together (shared radius and width), None when the fit fails."""
    from scipy.optimize import least_squares

    grid = _patch(frame, (a + b) / 2, math.ceil(np.hypot(*(a - b)) / 2 + 2 * ring_radius_px + 2))
    if grid is None:
        return None
    patch, gx, gy = grid

    def model(p: np.ndarray) -> np.ndarray:
        x1, y1, x2, y2, bg, a1, a2, r0, s = p
        s = abs(s) + 1e-3
        r1 = np.hypot(gx - x1, gy - y1)
        r2 = np.hypot(gx - x2, gy - y2)
        return (bg + a1 * np.exp(-0.5 * ((r1 - r0) / s) ** 2) + a2 * np.exp(-0.5 * ((r2 - r0) / s) ** 2)
                ).mean(axis=(2, 3))

    bg0 = float(np.percentile(patch, 20))
    amp = float(patch.max() - bg0)
    p0 = np.array([a[0], a[1], b[0], b[1], bg0, amp, amp, ring_radius_px, ring_sigma_px])
    try:
        sol = least_squares(lambda p: (model(p) - patch).ravel(), p0, method="lm", max_nfev=600)
    except ValueError:
        return None
    x1, y1, x2, y2, _bg, a1, a2, r0, _s = sol.x
    if not (a1 > 0 and a2 > 0 and 0.5 * ring_radius_px < r0 < 2 * ring_radius_px
            and np.sqrt(np.mean(sol.fun**2)) < 0.25 * min(a1, a2)):
        return None
    return float(np.hypot(x1 - x2, y1 - y2))


def radial_profile(frame: np.ndarray, x0: float, y0: float, background: float, r_max: float,
                   step: float = 0.25) -> np.ndarray:
    """Mean background-subtracted brightness in radius bins of ``step`` px about (x0, y0), (bins,) float."""
    half = math.ceil(r_max + 1)
    ix, iy = round(x0), round(y0)
    bins = np.arange(0, r_max + step, step)
    if iy - half < 0 or ix - half < 0 or iy + half >= frame.shape[0] or ix + half >= frame.shape[1]:
        return np.full(len(bins) - 1, np.nan)
    patch = frame[iy - half:iy + half + 1, ix - half:ix + half + 1].astype(float) - background
    k = np.arange(-half, half + 1)
    r = np.hypot(k[None, :] + ix - x0, k[:, None] + iy - y0)
    idx = np.digitize(r.ravel(), bins) - 1
    ok = (idx >= 0) & (idx < len(bins) - 1)
    total = np.bincount(idx[ok], weights=patch.ravel()[ok], minlength=len(bins) - 1)
    count = np.bincount(idx[ok], minlength=len(bins) - 1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def measure(frames: np.ndarray, masks: np.ndarray, diameter_guess_px: float = 6.0,
            dust_xy_px: np.ndarray | None = None, fit_every: int = 4) -> dict[str, float]:
    """All the statistics of the module's docstring, as a flat dict."""
    from scipy.spatial import cKDTree

    d_px = diameter_guess_px
    per_frame = [candidates(f, m, d_px) for f, m in zip(frames, masks, strict=False)]
    # Frames with the grey arrows of the note's field drawn over the plate give several times the balls'
    # count of maxima: left out.
    counts = np.array([len(c[0]) for c in per_frame])
    overlay = counts > 1.6 * np.median(counts)
    per_frame = [(np.empty((0, 2)), np.empty(0), 0.0) if o else c for c, o in zip(per_frame, overlay, strict=True)]
    # The diameter from the closest pairs: the mode of nearest-neighbour distances under 1.5 guesses.
    nn = []
    for xy, _, _ in per_frame:
        if len(xy) > 1:
            dist = cKDTree(xy).query(xy, 2)[0][:, 1]
            nn.append(dist[dist < 1.5 * d_px])
    nn = np.concatenate(nn) if nn else np.empty(0)
    fits: list[list[dict[str, float]]] = []
    pair_sources = []
    shadow_ratio = []
    touching = []
    for index, (f, (xy, h, _)) in enumerate(zip(frames, per_frame, strict=False)):
        # Rings are fitted in pairs of consecutive frames (for the roll), one pair in every `fit_every` frames.
        if len(xy) < 2 or index % fit_every > 1:
            fits.append([])
            continue
        tree = cKDTree(xy)
        n_close = np.array([len(v) - 1 for v in tree.query_ball_point(xy, 1.3 * d_px)])
        n_far = np.array([len(v) - 1 for v in tree.query_ball_point(xy, 2.2 * d_px)])
        n_pair = np.array([len(v) - 1 for v in tree.query_ball_point(xy, 1.5 * d_px)])
        touching.append(float(np.mean(np.array([len(v) - 1 for v in tree.query_ball_point(xy, 1.15 * d_px)])
                                      > 0)))
        iso = n_far == 0
        pair_sources.append((f, xy, n_pair))
        if iso.any() and (n_close >= 3).any():
            shadow_ratio.append(float(np.median(h[n_close >= 3]) / np.median(h[iso])))
        fits.append([r for r in (fit_ring(f, p, d_px) for p in xy[iso]) if r is not None])
    flat = [r for fr in fits for r in fr]
    get = {k: np.array([r[k] for r in flat]) for k in flat[0]} if flat else {}
    ring_outer = get["ring_radius_px"] + 1.1774 * get["ring_sigma_px"]
    # The diameter: close pairs (two candidates within 1.6 ring diameters, no third one within 1.5 guesses of
    # either) fitted as two rings; touching balls are one diameter apart, the mode of the distances.
    r_ring, s_ring = float(np.median(get["ring_radius_px"])), float(np.median(get["ring_sigma_px"]))
    pair_d = []
    for f, xy, n_pair in pair_sources:
        tree = cKDTree(xy)
        for i, j in tree.query_pairs(1.6 * 2 * (r_ring + s_ring)):
            if n_pair[i] == 1 and n_pair[j] == 1:
                dd = fit_pair(f, xy[i], xy[j], r_ring, s_ring)
                if dd is not None:
                    pair_d.append(dd)
    pair_d = np.array(pair_d)
    if len(pair_d) >= 5:
        # Touching balls are the closest pairs: the median of the distances from their 5th percentile to 10 % of
        # a diameter above it (the contact peak; farther pairs are merely close).
        first = float(np.percentile(pair_d, 5))
        mode = float(np.median(pair_d[(pair_d >= first) & (pair_d <= first + 0.1 * d_px)]))
    else:
        mode = float("nan")
    # Profiles about the fitted centres.
    prof = []
    for f, fr in zip(frames, fits, strict=False):
        for r in fr:
            prof.append(radial_profile(f, r["x"], r["y"], r["background"], 0.9 * d_px) / r["peak"])
    prof_mean = np.nanmean(np.array(prof), axis=0) if prof else np.empty(0)
    step = 0.25
    centre_over_peak = float(np.nanmean(prof_mean[:2]) / np.nanmax(prof_mean)) if prof else float("nan")
    # The roll: an isolated ball in consecutive frames; the ones that did not move give the estimator's noise.
    rolls, still = [], []
    for a, b in itertools.pairwise(fits):
        if not a or not b:
            continue
        pa = np.array([[r["x"], r["y"]] for r in a])
        pb = np.array([[r["x"], r["y"]] for r in b])
        dist, idx = cKDTree(pb).query(pa)
        for i, (dd, j) in enumerate(zip(dist, idx, strict=False)):
            if a[i]["uneven"] <= 0.1 or b[j]["uneven"] <= 0.1:
                continue
            turn = abs((b[j]["uneven_angle"] - a[i]["uneven_angle"] + np.pi) % (2 * np.pi) - np.pi) / (2 * np.pi)
            if 0.05 * d_px < dd < 0.6 * d_px:
                rolls.append((dd / (np.pi * d_px), turn))
            elif dd < 0.02 * d_px:
                still.append(turn)
    dust = measure_dust(frames, masks, d_px, float(np.median(get["peak"])) if flat else 1.0, dust_xy_px)
    plate = measure_plate(frames, masks, d_px)
    rolls_arr = np.array(rolls).reshape(-1, 2)
    out = {
        "frames": len(frames), "frames_with_overlay_left_out": int(overlay.sum()),
        "isolated_fits": len(flat),
        "diameter_px_from_pairs": mode, "close_pairs_fitted": len(pair_d),
        "close_pair_distance_percentiles_px": np.percentile(pair_d, [5, 25, 50, 75]).round(2).tolist()
        if len(pair_d) else [],
        "ring_outer_halfmax_diameter_px": float(2 * np.median(ring_outer)) if flat else float("nan"),
        "ring_radius_over_diameter": float(np.median(get["ring_radius_px"]) / mode) if flat else float("nan"),
        "ring_sigma_over_diameter": float(np.median(get["ring_sigma_px"]) / mode) if flat else float("nan"),
        "profile_peak_radius_over_diameter": float(np.nanargmax(prof_mean) * step + step / 2) / mode if prof
        else float("nan"),
        "centre_over_peak": centre_over_peak,
        "peak_over_background": float(np.median(get["peak"] / np.maximum(get["background"], 1))) if flat else 0,
        "peak_dn_median": float(np.median(get["peak"])) if flat else float("nan"),
        "peak_spread_cv": float(np.std(np.log(get["peak"]))) if flat else float("nan"),
        "uneven_mean": float(np.mean(get["uneven"])) if flat else float("nan"),
        "uneven_median": float(np.median(get["uneven"])) if flat else float("nan"),
        "uneven_p95": float(np.percentile(get["uneven"], 95)) if flat else float("nan"),
        "uneven_max": float(np.max(get["uneven"])) if flat else float("nan"),
        "roll_pairs": len(rolls_arr),
        "roll_turn_per_circumference": float(np.median(rolls_arr[:, 1] / np.maximum(rolls_arr[:, 0], 1e-9)))
        if len(rolls_arr) else float("nan"),
        "roll_turn_median_turns": float(np.median(rolls_arr[:, 1])) if len(rolls_arr) else float("nan"),
        "roll_distance_median_circumferences": float(np.median(rolls_arr[:, 0])) if len(rolls_arr)
        else float("nan"),
        "still_turn_median_turns": float(np.median(still)) if still else float("nan"),
        "still_pairs": len(still),
        "shadowed_peak_ratio": float(np.median(shadow_ratio)) if shadow_ratio else float("nan"),
        "touching_share_median": float(np.median(touching)) if touching else float("nan"),
        **dust, **plate,
    }
    return out


def measure_dust(frames: np.ndarray, masks: np.ndarray, d_px: float, ball_peak: float,
                 known_xy_px: np.ndarray | None = None) -> dict[str, float]:
    """Dust specks: bright spots of the median frame that are there in 90 % of the frames.

    ``known_xy_px`` (D, 2): measure at these places instead of finding them (a synthetic recording's
    ``truth_dust.csv``: its balls rest for most frames and would pass for dust in the median).
    """
    import cv2
    from scipy import ndimage

    med = np.median(frames, axis=0)
    mask = masks.all(axis=0)
    bg = cv2.medianBlur(np.clip(med, 0, 255).astype(np.uint8), 15).astype(np.float32)
    sig = np.where(mask, med - bg, 0)
    if known_xy_px is None:
        peak = (sig == ndimage.maximum_filter(sig, 5)) & (sig > 0.25 * ball_peak)
        ys, xs = np.nonzero(peak)
    else:
        # The brightest pixel next to each known speck.
        xs, ys = [], []
        for x, y in np.round(known_xy_px).astype(int):
            w = sig[y - 1:y + 2, x - 1:x + 2]
            dy, dx = np.unravel_index(np.argmax(w), w.shape)
            xs.append(x - 1 + dx)
            ys.append(y - 1 + dy)
        xs, ys = np.array(xs, int), np.array(ys, int)
    sizes, levels, seen = [], [], []
    for x, y in zip(xs, ys, strict=False):
        p = sig[max(0, y - 3):y + 4, max(0, x - 3):x + 4]
        sizes.append(2 * math.sqrt(float((p > 0.5 * sig[y, x]).sum()) / math.pi))
        levels.append(float(sig[y, x]) / ball_peak)
        each = frames[:, y, x] - bg[y, x]
        seen.append(float(np.mean(each > 0.5 * sig[y, x])))
    keep = np.array(seen) >= 0.9 if seen else np.zeros(0, bool)
    sizes_a, levels_a = np.array(sizes)[keep], np.array(levels)[keep]
    return {"dust_count": int(keep.sum()),
            "dust_size_px_median": float(np.median(sizes_a)) if keep.any() else float("nan"),
            "dust_size_px_range": [float(sizes_a.min()), float(sizes_a.max())] if keep.any() else [],
            "dust_over_ball_peak_median": float(np.median(levels_a)) if keep.any() else float("nan"),
            "dust_over_ball_peak_range": [float(levels_a.min()), float(levels_a.max())] if keep.any() else [],
            "dust_xy_px": [[int(x), int(y)] for x, y, k in zip(xs, ys, keep, strict=False) if k]}


def measure_plate(frames: np.ndarray, masks: np.ndarray, d_px: float) -> dict[str, float]:
    """The plate's level, texture and gradient (see the module's step 8)."""
    import cv2

    med = np.median(frames, axis=0)
    mask = masks.all(axis=0)
    level = cv2.medianBlur(np.clip(med, 0, 255).astype(np.uint8), 31).astype(np.float32)
    ys, xs = np.nonzero(mask)
    a = np.column_stack([xs, ys, np.ones_like(xs)]).astype(float)
    coef = np.linalg.lstsq(a, level[ys, xs].astype(float), rcond=None)[0]
    plane = a @ coef
    f0 = frames[len(frames) // 2]
    hp = f0 - cv2.GaussianBlur(f0, (0, 0), 2 * d_px)
    base = float(np.median(level[mask]))
    return {"plate_level_dn": base,
            "plate_gradient_over_level": float((plane.max() - plane.min()) / max(base, 1)),
            "plate_texture_over_level": float(1.4826 * np.median(np.abs(hp[mask] - np.median(hp[mask])))
                                             / max(base, 1)),
            "plate_level_p10_p90_dn": [float(np.percentile(level[mask], 10)), float(np.percentile(level[mask], 90))]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("path", nargs="?", default=str(REAL_GIF), help="GIF or synthetic recording folder")
    parser.add_argument("--diameter-px", type=float, default=6.0, help="first guess of the ball diameter")
    parser.add_argument("--frames", type=int, default=140, help="frames of a recording to measure")
    parser.add_argument("--json", help="write the numbers here")
    args = parser.parse_args(argv)
    path = Path(args.path)
    if not path.exists():
        print(f"{path}: not found", file=sys.stderr)
        return 2
    frames, masks = load_gif(path) if path.is_file() else load_recording(path, args.frames)
    dust_xy = None
    if path.is_dir() and (path / "truth_dust.csv").exists():
        import pandas as pd

        dust_xy = pd.read_csv(path / "truth_dust.csv")[["x_px", "y_px"]].to_numpy()
    stats = measure(frames, masks, args.diameter_px, dust_xy)
    for k, v in stats.items():
        if k != "dust_xy_px":
            print(f"{k:40s} {v if not isinstance(v, float) else round(v, 4)}")
    if args.json:
        Path(args.json).write_text(json.dumps(stats, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
