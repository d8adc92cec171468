"""Synthetic recordings with known truth: what the lab's camera would see while a truth plate is played.

The plate is seen from above with a slight perspective tilt, under an uneven LED ring light, with a faint
surface texture. Solder balls are anti-aliased, sphere-shaded discs at sub-pixel positions with a spread of
sizes and brightness. Frames get shot and read noise, motion blur while a note plays (particles hop along
their path during the exposure) and lossy compression (MPEG-4 video or JPEG images).

Particles follow the truth plate: during a play a particle moves from its start position by the truth mean
displacement plus Gaussian noise with the truth's per-axis standard deviation (sampled at the start
position), along a jittered path; it rests between plays. Balls that come closer than
``min_separation_diameters`` diameters are pushed apart (they collide on the real plate); a ball whose end
position is off the plate falls off and is gone. Fresh balls are sprinkled between plays to keep ``n`` on
the plate. The true positions of every frame go to ``truth_tracks.parquet`` in the recording folder.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import struct
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import InputError
from .fileio import atomic_folder, check_output_folder, provenance, write_parquet_table
from .plate_model import PlateModel
from .recording import (
    DEFAULT_PARTICLE_DIAMETER_MM,
    RECORDING_FORMAT_VERSION,
    homography,
    mm_to_px,
    pair_filename,
    write_recording_json,
)
from .tables import PLAYS, TRUTH_TRACKS, table_metadata

__all__ = ["TRUTH_FILE", "SynthRecordingParameters", "synth_recording"]

logger = logging.getLogger(__name__)

#: Name of the ground-truth table written into the recording folder.
TRUTH_FILE = "truth_tracks.parquet"


@dataclass(frozen=True)
class SynthRecordingParameters:
    """Everything that shapes a synthetic recording (lengths in mm, times in frames unless named)."""

    n_particles: int = 600
    """Balls kept on the plate (fresh ones are sprinkled between plays to top up)."""
    plays_per_note: int = 6
    """Plays of every note, in a random order."""
    size_px: int = 512
    """Frame width and height, pixels."""
    layout: str = "video"
    """``video`` (MPEG-4), ``images`` (JPEG sequence in frames/) or ``pairs`` (the lab's before/after pairs)."""
    seed: int = 0
    fps: float = 42.0
    rest_frames: int = 3
    """Silent frames between two plays (the balls are sprinkled after the first of them)."""
    reset_every: int = 4
    """Every this many plays all balls are swept off and a fresh set is sprinkled, as the lab does to keep
    the plate evenly covered (balls gather on nodal lines otherwise); 0: never."""
    particle_diameter_mm: float = DEFAULT_PARTICLE_DIAMETER_MM
    diameter_spread: float = 0.05
    """Relative standard deviation of the ball diameters."""
    min_separation_diameters: float = 1.6
    """Balls closer than this (centre to centre, in diameters) are pushed apart after each play."""
    plate_fill: float = 0.86
    """Share of the frame width the plate spans."""
    tilt: float = 0.015
    """Size of the perspective distortion of the corners, share of the frame."""
    exposure: float = 0.5
    """Exposure time as a share of the frame interval (sets the motion blur)."""
    path_jitter_mm: float = 0.04
    """RMS of the hopping about the straight path during a play."""
    read_noise_dn: float = 1.8
    shot_noise_gain: float = 0.03
    """Shot-noise variance per grey level, DN."""
    quality: int = 92
    """JPEG quality for images and pairs."""


def _corners(size: int, params: SynthRecordingParameters, rng: np.random.Generator) -> np.ndarray:
    half = params.plate_fill * size / 2
    c = (size - 1) / 2
    base = np.array([[c - half, c - half], [c + half, c - half], [c + half, c + half], [c - half, c + half]])
    return base + rng.uniform(-1, 1, (4, 2)) * params.tilt * size


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    import cv2

    noise = rng.standard_normal(shape).astype(np.float32)
    out = cv2.GaussianBlur(noise, (0, 0), sigma)
    return out / (out.std() + 1e-12)


def _background(size: int, corners: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Reflectance (0-1) of the scene without balls, and the illumination map, both (size, size) float32."""
    import cv2

    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    mask = np.zeros((size, size), np.uint8)
    cv2.fillConvexPoly(mask, np.round(corners * 16).astype(np.int32), 255, lineType=cv2.LINE_AA, shift=4)
    inside = mask.astype(np.float32) / 255.0
    texture = 0.012 * _smooth_noise(rng, (size, size), 1.2) + 0.010 * _smooth_noise(rng, (size, size), 6.0)
    # A few faint polishing scratches on the plate.
    scratches = np.zeros((size, size), np.float32)
    for _ in range(6):
        p0 = rng.uniform(0, size, 2)
        p1 = p0 + rng.normal(0, size / 4, 2)
        cv2.line(scratches, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 1.0, 1, cv2.LINE_AA)
    plate = 0.34 + texture + 0.015 * cv2.GaussianBlur(scratches, (0, 0), 0.7)
    mount = 0.12 + 0.02 * _smooth_noise(rng, (size, size), 3.0)
    reflectance = inside * plate + (1 - inside) * mount
    # Ring light: bright rim, falling off towards the corners, with a slight tilt of the light.
    c = (size - 1) / 2
    r = np.hypot(xx - c, yy - c) / (size / 2)
    g = rng.normal(0, 1, 2)
    illum = (1.0 - 0.22 * r**2 + 0.06 * (g[0] * (xx - c) + g[1] * (yy - c)) / size
             + 0.05 * np.exp(-((r - 0.75) ** 2) / 0.02))
    return reflectance.astype(np.float32), illum.astype(np.float32)


class _Renderer:
    """Draws anti-aliased, sphere-shaded balls (with motion blur) onto the background."""

    def __init__(self, size: int, reflectance: np.ndarray, illum: np.ndarray, params: SynthRecordingParameters,
                 rng: np.random.Generator, max_radius_px: float) -> None:
        self.size = size
        self.reflectance = reflectance
        self.illum = illum * 255.0
        self.params = params
        self.rng = rng
        self.max_radius_px = max_radius_px
        self.bank = rng.standard_normal((6, size, size)).astype(np.float32)

    def frame(self, xy_px: np.ndarray, radius_px: np.ndarray, bright: np.ndarray) -> np.ndarray:
        """One frame, uint8 (size, size).

        ``xy_px`` is (n, s, 2): ``s`` sub-exposure positions of each ball (one when at rest).
        """
        size = self.size
        image = self.reflectance.copy()
        if len(xy_px):
            centre = xy_px.mean(axis=1)
            spread = float(np.abs(xy_px - centre[:, None, :]).max()) if xy_px.shape[1] > 1 else 0.0
            half = math.ceil(self.max_radius_px + spread + 1.5)
            k = np.arange(-half, half + 1, dtype=np.int32)
            ic = np.round(centre).astype(np.int32)
            px = ic[:, 0, None, None] + k[None, None, :]
            py = ic[:, 1, None, None] + k[None, :, None]
            cover = np.zeros((len(ic), k.size, k.size), np.float32)
            shade = np.zeros_like(cover)
            r = radius_px[:, None, None].astype(np.float32)
            inv_r2 = 1.0 / (r * r)
            pxf, pyf = px.astype(np.float32), py.astype(np.float32)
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
            px_b = np.broadcast_to(px, cover.shape)
            py_b = np.broadcast_to(py, cover.shape)
            ok = (px_b >= 0) & (px_b < size) & (py_b >= 0) & (py_b < size) & (cover > 0)
            flat = (py_b * size + px_b)[ok]
            base = image.ravel()[flat]
            delta = (shade * bright[:, None, None].astype(np.float32))[ok] - cover[ok] * base
            image += np.bincount(flat, weights=delta, minlength=size * size).reshape(size, size).astype(
                np.float32)
        signal = image * self.illum
        sigma = np.sqrt(self.params.read_noise_dn**2 + self.params.shot_noise_gain * signal)
        noise = self.bank[self.rng.integers(len(self.bank))]
        if self.rng.random() < 0.5:
            noise = noise[::-1]
        if self.rng.random() < 0.5:
            noise = noise[:, ::-1]
        return np.clip(signal + sigma * noise + 0.5, 0, 255).astype(np.uint8)


class _Writer:
    def __init__(self, folder: Path, layout: str, size: int, fps: float, quality: int, name: str) -> None:
        import cv2

        self.folder = folder
        self.layout = layout
        self.quality = quality
        self.name = name
        self.count = 0
        if layout == "video":
            self.path = folder / "video.mp4"
            # A frame that cannot be written (a full disk) is a warning line per frame from OpenCV, and no error:
            # quiet here, the finished file is checked instead (close()).
            self.log_level = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
            self.video = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (size, size),
                                         isColor=False)
            if not self.video.isOpened():
                cv2.utils.logging.setLogLevel(self.log_level)
                raise RuntimeError("OpenCV cannot write MPEG-4 video (mp4v) here")
        elif layout == "images":
            (folder / "frames").mkdir()

    def write(self, image: np.ndarray, filename: str | None = None) -> None:
        import cv2

        if self.layout == "video":
            self.video.write(image)
        else:
            name = filename or f"frames/{self.count:06d}.jpg"
            ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            (self.folder / name).write_bytes(data.tobytes())
        self.count += 1

    def close(self) -> None:
        """Finish the output; raises InputError for a video that could not be written completely."""
        self.release()
        if self.layout == "video" and not _mp4_complete(self.path):
            raise InputError(self.path, f"cannot write ({_write_failure(self.path)})")

    def release(self) -> None:
        """Close the video file and give OpenCV its log level back (again: nothing)."""
        import cv2

        if self.layout == "video" and self.video is not None:
            self.video.release()
            self.video = None
            cv2.utils.logging.setLogLevel(self.log_level)

    def __enter__(self) -> _Writer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _write_failure(path: Path) -> str:
    """Why a file that OpenCV wrote is incomplete, in the OS's words when it can be told (OpenCV only warns)."""
    try:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY and path.stat().st_size >= limit:
            return os.strerror(errno.EFBIG)
    except ImportError:  # pragma: no cover - not POSIX
        pass
    if hasattr(os, "statvfs") and os.statvfs(path.parent).f_bavail == 0:
        return os.strerror(errno.ENOSPC)
    return "the video is incomplete: OpenCV could not write every frame"


def _mp4_complete(path: Path) -> bool:
    """Whether an MPEG-4 file is whole: its boxes tile the file exactly and the index (``moov``) is there."""
    size = path.stat().st_size
    offset, has_index = 0, False
    with open(path, "rb") as fh:
        while offset < size:
            fh.seek(offset)
            header = fh.read(8)
            if len(header) < 8:
                return False
            length, kind = struct.unpack(">I4s", header)
            if length == 1:  # a 64-bit length follows
                wide = fh.read(8)
                if len(wide) < 8:
                    return False
                length = struct.unpack(">Q", wide)[0]
            elif length == 0:  # the box runs to the end of the file
                length = size - offset
            if length < 8:
                return False
            has_index |= kind == b"moov"
            offset += length
    return offset == size and has_index


def _sprinkle(rng: np.random.Generator, xy: np.ndarray, n_new: int, size_mm: tuple[float, float],
              margin_mm: float, sep_mm: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    out = []
    pts = list(xy)
    tries = 0
    while len(out) < n_new and tries < 200 * max(n_new, 1):
        tries += 1
        p = rng.uniform([margin_mm, margin_mm], [size_mm[0] - margin_mm, size_mm[1] - margin_mm])
        if pts:
            tree_d = np.min(np.hypot(*(np.asarray(pts) - p).T)) if len(pts) < 64 else \
                cKDTree(np.asarray(pts)).query(p)[0]
            if tree_d < sep_mm:
                continue
        pts.append(p)
        out.append(p)
    return np.asarray(out, float).reshape(-1, 2)


def _separate(xy: np.ndarray, sep_mm: float, iterations: int = 8) -> np.ndarray:
    """Push balls closer than ``sep_mm`` apart (each moves half the overlap)."""
    from scipy.spatial import cKDTree

    xy = xy.copy()
    for _ in range(iterations):
        if len(xy) < 2:
            break
        pairs = cKDTree(xy).query_pairs(sep_mm, output_type="ndarray")
        if not len(pairs):
            break
        i, j = pairs[:, 0], pairs[:, 1]
        d = xy[j] - xy[i]
        dist = np.hypot(d[:, 0], d[:, 1])
        dist = np.where(dist < 1e-9, 1e-9, dist)
        push = ((sep_mm * 1.001 - dist) / 2 / dist)[:, None] * d
        moves = np.zeros_like(xy)
        np.add.at(moves, i, -push)
        np.add.at(moves, j, push)
        xy += moves
    return xy


def synth_recording(truth: PlateModel, out: str | os.PathLike[str],
                    params: SynthRecordingParameters | None = None, *, progress: bool = True,
                    truth_source: str | os.PathLike[str] | None = None, force: bool = False) -> dict[str, Any]:
    """Write a synthetic recording of ``truth`` into the folder ``out``.

    Parameters
    ----------
    truth : PlateModel
        The plate the balls follow.
    out : path-like
        Recording folder to create. It is built beside it in a temporary folder (``.NAME.partial-*``) and swapped
        in when complete: a failure or an interrupt leaves no trace and an existing ``out`` as it was.
    params : SynthRecordingParameters, optional
        Defaults: 600 balls, 6 plays per note, 512 x 512 px MPEG-4 video, swept every 4 plays.
    progress : bool
        Show a progress bar on stderr.
    truth_source : path-like, optional
        File the truth plate was read from (recorded in the provenance).
    force : bool
        Replace an existing ``out`` (once the new recording is complete); without it an existing ``out`` is
        refused.

    Returns
    -------
    dict
        Summary: ``n_frames``, ``n_plays``, ``n_particles_total`` (balls ever on the plate),
        ``n_fallen`` (balls that left the plate), ``n_collisions`` (balls pushed apart), ``layout``.

    Raises
    ------
    InputError
        ``out`` exists (without ``force``) or cannot be written: a file, a parent that is a file, a read-only
        folder (all checked before any frame is drawn), a full disk.
    """
    from tqdm import tqdm

    p = params or SynthRecordingParameters()
    if p.layout not in ("video", "images", "pairs"):
        raise ValueError(f"layout must be video, images or pairs, got {p.layout!r}")
    out = check_output_folder(out, force=force)
    rng = np.random.default_rng(p.seed)
    size = int(p.size_px)
    width_mm, height_mm = truth.plate_size_mm
    corners = _corners(size, p, rng)
    h = homography(corners, (width_mm, height_mm))
    px_per_mm = float(np.mean([np.linalg.norm(corners[1] - corners[0]) / width_mm,
                               np.linalg.norm(corners[3] - corners[0]) / height_mm]))
    reflectance, illum = _background(size, corners, rng)
    n_play_frames = max(1, round(truth.notes["duration_ms"].iloc[0] / 1000.0 * p.fps))
    max_radius = p.particle_diameter_mm * (1 + 4 * p.diameter_spread) / 2 * px_per_mm * 1.1
    renderer = _Renderer(size, reflectance, illum, p, rng, max_radius)
    sep = p.min_separation_diameters * p.particle_diameter_mm
    margin = p.particle_diameter_mm

    notes = truth.notes
    order = np.concatenate([rng.permutation(truth.n_notes) for _ in range(p.plays_per_note)])
    # Built in a temporary folder beside `out`, swapped in when complete: an interrupt or a full disk leaves
    # an existing recording as it was.
    name = out.name
    bar = tqdm(total=len(order), desc="synth-recording", unit="play", disable=None if progress else True, leave=False)
    with atomic_folder(out, force=force) as tmp, bar, _Writer(tmp, p.layout, size, p.fps, p.quality, name) as writer:
        # Ball state.
        xy = _sprinkle(rng, np.empty((0, 2)), p.n_particles, (width_mm, height_mm), margin, sep)
        ids = np.arange(len(xy))
        next_id = len(xy)
        diam = p.particle_diameter_mm * np.exp(rng.normal(0, p.diameter_spread, len(xy)))
        bright = rng.uniform(0.85, 1.0, len(xy))
        truth_rows: list[pd.DataFrame] = []
        plays_rows = []
        frame_no = 0
        n_fallen = 0
        n_collisions = 0
        exp_sub = 4

        def emit(positions_mm: np.ndarray, moving: bool, play: int, filename: str | None = None,
                 truth_mm: np.ndarray | None = None) -> None:
            """Render and write one frame; positions (n, s, 2) in mm of the visible balls."""
            nonlocal frame_no
            vis = np.all((positions_mm[..., 0] >= 0) & (positions_mm[..., 0] <= width_mm)
                         & (positions_mm[..., 1] >= 0) & (positions_mm[..., 1] <= height_mm), axis=1)
            pos_px = mm_to_px(h, positions_mm[vis])
            image = renderer.frame(pos_px, diam[vis] / 2 * px_per_mm, bright[vis])
            writer.write(image, filename)
            centre_mm = positions_mm[vis].mean(axis=1) if truth_mm is None else truth_mm[vis]
            centre_px = mm_to_px(h, centre_mm)
            truth_rows.append(pd.DataFrame({
                "frame": np.full(int(vis.sum()), frame_no, np.int64), "particle": ids[vis].astype(np.int64),
                "x_px": centre_px[:, 0], "y_px": centre_px[:, 1], "x_mm": centre_mm[:, 0], "y_mm": centre_mm[:, 1],
                "diameter_mm": diam[vis], "moving": np.full(int(vis.sum()), moving), "play": np.full(
                    int(vis.sum()), play, np.int64)}))
            frame_no += 1

        rest_before = p.rest_frames
        for k, note in enumerate(order):
            note = int(note)
            row = notes.iloc[note]
            # Silent frames before the play; the first ones still show the balls that were there, then the
            # freshly sprinkled ones appear.
            if p.layout == "pairs":
                start = frame_no
                emit(xy[:, None, :], False, -1, pair_filename(name, k, row["frequency_hz"], row["duration_ms"],
                                                              row["amplitude"] if np.isfinite(row["amplitude"])
                                                              else 1.0, "in"))
            else:
                for _ in range(rest_before):
                    emit(xy[:, None, :], False, -1)
                start = frame_no - 1
            # The play.
            mean = truth.displacement(note, xy)
            std = truth.noise_std(note, xy)
            mean = np.nan_to_num(mean)
            std = np.nan_to_num(std)
            end_xy = xy + mean + std * rng.standard_normal(xy.shape)
            on_plate = ((end_xy[:, 0] >= 0) & (end_xy[:, 0] <= width_mm) & (end_xy[:, 1] >= 0)
                        & (end_xy[:, 1] <= height_mm))
            if on_plate.sum() > 1:
                separated = _separate(end_xy[on_plate], sep)
                moved = np.hypot(*(separated - end_xy[on_plate]).T) > 1e-9
                n_collisions += int(moved.sum())
                end_xy[on_plate] = separated
            if p.layout != "pairs":
                n = len(xy)
                # Jittered path: a Brownian bridge about the straight line from start to end.
                m = n_play_frames * exp_sub
                steps = rng.standard_normal((n, m + 1, 2)) * (p.path_jitter_mm / math.sqrt(m / 4))
                walk = np.cumsum(steps, axis=1)
                t_grid = np.linspace(0, 1, m + 1)
                bridge = walk - t_grid[None, :, None] * walk[:, -1:, :]
                ease = 0.5 - 0.5 * np.cos(np.pi * t_grid)
                path = xy[:, None, :] + ease[None, :, None] * (end_xy - xy)[:, None, :] + bridge
                for f in range(n_play_frames):
                    # Sub-exposure samples around the frame's mid-exposure time.
                    centre = (f + 0.5) * exp_sub
                    idx = np.clip(np.round(centre + (np.arange(exp_sub) - (exp_sub - 1) / 2) * p.exposure).astype(int),
                                  0, m)
                    emit(path[:, idx, :], True, k)
            xy = end_xy
            # Balls off the plate fall and are gone.
            gone = ~on_plate
            n_fallen += int(gone.sum())
            if p.layout == "pairs":
                emit(xy[:, None, :], False, -1, pair_filename(name, k, row["frequency_hz"], row["duration_ms"],
                                                              row["amplitude"] if np.isfinite(row["amplitude"])
                                                              else 1.0, "out"))
                end = frame_no - 1
            else:
                emit(xy[:, None, :], False, -1)
                end = frame_no - 1
            plays_rows.append({"play": k, "note": str(row["name"]),
                               "frequency_hz": round(float(row["frequency_hz"]), 3),
                               "amplitude": round(float(row["amplitude"]), 4), "duration_ms": float(row["duration_ms"]),
                               "start_frame": start, "end_frame": end})
            if p.reset_every and (k + 1) % p.reset_every == 0:
                gone[:] = True
            xy, ids, diam, bright = xy[~gone], ids[~gone], diam[~gone], bright[~gone]
            # Sprinkle fresh balls to top the plate up.
            new = _sprinkle(rng, xy, p.n_particles - len(xy), (width_mm, height_mm), margin, sep)
            if len(new):
                xy = np.vstack([xy, new])
                ids = np.concatenate([ids, np.arange(next_id, next_id + len(new))])
                next_id += len(new)
                diam = np.concatenate([diam, p.particle_diameter_mm * np.exp(rng.normal(0, p.diameter_spread,
                                                                                        len(new)))])
                bright = np.concatenate([bright, rng.uniform(0.85, 1.0, len(new))])
            rest_before = p.rest_frames - 1
            bar.update()
        if p.layout != "pairs":
            emit(xy[:, None, :], False, -1)
        writer.close()

        info = {
            "format_version": RECORDING_FORMAT_VERSION,
            "name": name,
            "plate_size_mm": [width_mm, height_mm],
            "corners_px": {"top_left": corners[0].tolist(), "top_right": corners[1].tolist(),
                           "bottom_right": corners[2].tolist(), "bottom_left": corners[3].tolist()},
            "particle_diameter_mm": p.particle_diameter_mm,
            "particle_polarity": "bright",
            "camera": f"synthetic {size}x{size} 8-bit grayscale, {p.fps:g} frames/s, exposure "
                      f"{p.exposure:g} of the frame interval",
            "material": "synthetic plate; solder balls (Sn/Pb) on silicon",
            "synthetic": True,
        }
        if p.layout != "pairs":
            info["fps"] = p.fps
            info["frames"] = "video.mp4" if p.layout == "video" else "frames"
            pd.DataFrame(plays_rows, columns=list(PLAYS.columns)).to_csv(tmp / "plays.csv", index=False)
        write_recording_json(tmp / "recording.json", info)
        truth_tracks = pd.concat(truth_rows, ignore_index=True)
        truth_tracks["recording"] = name
        prov = provenance("chladni synth-recording", asdict(p),
                          sources=[truth_source] if truth_source else None, upstream=[truth.provenance])
        write_parquet_table(truth_tracks[list(TRUTH_TRACKS.columns)], tmp / TRUTH_FILE,
                            table_metadata(TRUTH_TRACKS, plate_size_mm=(width_mm, height_mm), recording=info,
                                           provenance=prov))
    summary = {"n_frames": frame_no, "n_plays": len(order), "n_particles_total": int(next_id),
               "n_fallen": n_fallen, "n_collisions": n_collisions, "layout": p.layout, "px_per_mm": px_per_mm}
    logger.info("synthetic recording %s: %s", out, summary)
    return summary

