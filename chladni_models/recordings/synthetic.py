"""Synthetic recordings with known truth: what the lab's camera would see while a truth plate is played.

The frames are drawn by :class:`~chladni_models.recordings.camera.SyntheticCamera`: the plate from above with a
slight perspective tilt; in the ``clean`` look sphere-shaded filled discs on a grey plate under an uneven LED
ring light, in the ``realistic`` look rings with an uneven side that turns as the balls roll, shadows in
clusters, dust specks and a dark textured plate (calibrated to real footage, ``docs/recording-format.md``).
Frames get shot and read noise, motion blur while a note plays (particles hop along their path during the
exposure) and lossy compression (MPEG-4 video or JPEG images).

Particles follow the truth plate: during a play a particle moves from its start position by the truth mean
displacement plus Gaussian noise with the truth's per-axis standard deviation (sampled at the start
position), along a jittered path; it rests between plays. Balls that come closer than
``min_separation_diameters`` diameters are pushed apart (they collide on the real plate), except the
``touching_fraction`` of them kept in touching pairs that move as one; a ball whose end
position is off the plate falls off and is gone. Fresh balls are sprinkled between plays to keep ``n`` on
the plate. The true positions of every frame go to ``truth_tracks.parquet`` in the recording folder (with
``touching`` and ``shadowed`` flags), the dust specks to ``truth_dust.csv``.

Why this module is long (a little longer than 550 lines): the balls' bookkeeping through plays, falls,
sprinkles and sweeps now also keeps touching pairs together; the writer and its check that a video is whole
sit here too, the first seam to split along.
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

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import atomic_folder, check_output_folder, provenance, write_parquet_table
from chladni_models.core.tables import PLAYS, TRUTH_TRACKS, table_metadata
from chladni_models.plates.model import PlateModel
from chladni_models.recordings.camera import SyntheticCamera
from chladni_models.recordings.clusters import separate_balls, touching_mask
from chladni_models.recordings.folder import (
    DEFAULT_PARTICLE_DIAMETER_MM,
    RECORDING_FORMAT_VERSION,
    pair_filename,
    write_recording_json,
)
from chladni_models.recordings.homography import mm_to_px
from chladni_models.recordings.look import DEFAULT_LOOK, LOOKS, REALISTIC_NOISE, SHADOWED_LIGHT

__all__ = ["DUST_FILE", "MAX_DUST", "TRUTH_FILE", "SynthRecordingParameters", "camera_options", "frame_size_px",
           "max_particles", "synth_recording"]

logger = logging.getLogger(__name__)

#: Name of the ground-truth table written into the recording folder.
TRUTH_FILE = "truth_tracks.parquet"
#: Name of the dust specks' table written into the recording folder (no rows in the clean look).
DUST_FILE = "truth_dust.csv"
#: Dust specks on the plate in the realistic look unless told (the shared real footage's density of specks:
#: docs/recording-format.md, "Calibration of the realistic look").
DEFAULT_DUST = 12
#: Dust specks at most (each is drawn as a patch of its own in every frame; far more than real footage shows).
MAX_DUST = 10_000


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
    look: str = DEFAULT_LOOK
    """``realistic`` (rings with an uneven side that turns as they roll, dust, shadows in clusters) or
    ``clean`` (the original filled discs); see :mod:`chladni_models.recordings.camera`."""
    polarity: str = "bright"
    """Realistic look: ``bright`` balls on a dark plate or ``dark`` balls on a bright plate."""
    dust: int | None = None
    """Realistic look: dust specks on the plate (None: :data:`DEFAULT_DUST`)."""
    touching_fraction: float = 0.0
    """Share of the balls kept in contact with a neighbour (pairs that move together)."""
    camera: tuple[tuple[str, Any], ...] = ()
    """Further :class:`~chladni_models.recordings.look.CameraLook` options as (name, value) pairs."""


def frame_size_px(px_per_mm: float, plate_size_mm: tuple[float, float], plate_fill: float = 0.86) -> int:
    """The square frame side (px) that puts ``px_per_mm`` on the plate when it spans ``plate_fill`` of the frame."""
    return math.ceil(px_per_mm * max(plate_size_mm) / plate_fill)


def max_particles(plate_size_mm: tuple[float, float], p: SynthRecordingParameters) -> int:
    """Balls that can be sprinkled at once on a plate of ``plate_size_mm`` (W, H) mm, each
    ``p.min_separation_diameters`` diameters clear of the others and one diameter from the edge: 40 % of the
    area covered by discs of that separation (random sprinkling jams at 55 %, and slows long before)."""
    sep = p.min_separation_diameters * p.particle_diameter_mm
    margin = p.particle_diameter_mm
    area = max(plate_size_mm[0] - 2 * margin, 0.0) * max(plate_size_mm[1] - 2 * margin, 0.0)
    return int(0.4 * area / (math.pi * sep ** 2 / 4))


def camera_options(p: SynthRecordingParameters) -> dict[str, Any]:
    """The :class:`~chladni_models.recordings.camera.SyntheticCamera` options of a recording's parameters."""
    out: dict[str, Any] = {"plate_fill": p.plate_fill, "tilt": p.tilt, "exposure": p.exposure,
                           "diameter_spread": p.diameter_spread, "read_noise_dn": p.read_noise_dn,
                           "shot_noise_gain": p.shot_noise_gain}
    if p.look != "clean":
        out["polarity"] = p.polarity
        out["dust"] = DEFAULT_DUST if p.dust is None else int(p.dust)
        # The real footage is quieter than the clean look's sensor (measured in docs/recording-format.md,
        # "Calibration of the realistic look").
        out.update(REALISTIC_NOISE)
    out.update(dict(p.camera))
    return out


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


def _pair_up(rng: np.random.Generator, xy: np.ndarray, diam: np.ndarray, mates: np.ndarray, pool: np.ndarray,
             n_pairs: int, sep_mm: float, size_mm: tuple[float, float], margin_mm: float) -> int:
    """Make ``n_pairs`` touching pairs out of the unpaired balls ``pool`` (indices), in place; returns the number made.

    The second ball of a pair is moved to touch the first at a random angle, clear (``sep_mm``) of every other
    ball and of the plate's edge; a pair that finds no such place in 16 tries is not made.
    """
    from scipy.spatial import cKDTree

    pool = [int(v) for v in rng.permutation(pool) if mates[v] < 0]
    made = 0
    tree = cKDTree(xy)
    while made < n_pairs and len(pool) >= 2:
        i, j = pool.pop(), pool.pop()
        contact = (diam[i] + diam[j]) / 2
        for angle in rng.uniform(0, 2 * np.pi, 16):
            q = xy[i] + contact * np.array([np.cos(angle), np.sin(angle)])
            if not (margin_mm <= q[0] <= size_mm[0] - margin_mm and margin_mm <= q[1] <= size_mm[1] - margin_mm):
                continue
            near = [k for k in tree.query_ball_point(q, sep_mm) if k not in (i, j)]
            if near:
                continue
            xy[j] = q
            mates[i], mates[j] = j, i
            tree = cKDTree(xy)
            made += 1
            break
    return made


def _follow_mates(path: np.ndarray, mates: np.ndarray, offset_start: np.ndarray, offset_end: np.ndarray,
                  ease: np.ndarray) -> None:
    """Make the second ball of each touching pair ride along with the first, in place.

    ``path`` (n, m, 2): positions over the play; ``offset_start``/``offset_end`` (n, 2): the second ball's place
    relative to the first before and after the play (the pair turns about its contact as it goes).
    """
    lead = np.nonzero(mates > np.arange(len(mates)))[0]
    if not len(lead):
        return
    follow = mates[lead]
    a0 = np.arctan2(offset_start[follow, 1], offset_start[follow, 0])
    a1 = np.arctan2(offset_end[follow, 1], offset_end[follow, 0])
    turn = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    length = np.hypot(*offset_start[follow].T)
    angle = a0[:, None] + turn[:, None] * ease[None, :]
    path[follow] = path[lead] + length[:, None, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)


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
    from chladni_models.core.progress import progress_bar

    p = params or SynthRecordingParameters()
    if p.layout not in ("video", "images", "pairs"):
        raise ValueError(f"layout must be video, images or pairs, got {p.layout!r}")
    if p.look not in LOOKS:
        raise ValueError(f"look must be one of {', '.join(LOOKS)}, got {p.look!r}")
    if not 0 <= p.touching_fraction <= 0.5:
        raise ValueError(f"touching_fraction must be 0-0.5, got {p.touching_fraction!r}")
    most = max_particles(truth.plate_size_mm, p)
    if not 1 <= p.n_particles <= most:
        raise ValueError(f"n_particles must be 1-{most} on this plate, got {p.n_particles}")
    if p.dust is not None and not 0 <= p.dust <= MAX_DUST:
        raise ValueError(f"dust must be 0-{MAX_DUST}, got {p.dust}")
    out = check_output_folder(out, force=force)
    touching = p.touching_fraction > 0
    rng = np.random.default_rng(p.seed)
    size = int(p.size_px)
    width_mm, height_mm = truth.plate_size_mm
    # The camera draws its static scene from the same generator as the balls, so that a clean recording of a
    # seed is the one the project's original renderer made.
    camera = SyntheticCamera(plate_size_mm=(width_mm, height_mm), frame_px=size,
                             particle_diameter_mm=p.particle_diameter_mm, look=p.look, seed=p.seed, rng=rng,
                             **camera_options(p))
    corners = camera.corners_px
    h = camera.homography_px_to_mm
    px_per_mm = camera.px_per_mm
    n_play_frames = max(1, round(truth.notes["duration_ms"].iloc[0] / 1000.0 * p.fps))
    sep = p.min_separation_diameters * p.particle_diameter_mm
    margin = p.particle_diameter_mm

    notes = truth.notes
    order = np.concatenate([rng.permutation(truth.n_notes) for _ in range(p.plays_per_note)])
    # Built in a temporary folder beside `out`, swapped in when complete: an interrupt or a full disk leaves
    # an existing recording as it was.
    name = out.name
    bar = progress_bar(total=len(order), desc="synth-recording", unit="play", disable=None if progress else True,
                       leave=False)
    with atomic_folder(out, force=force) as tmp, bar, _Writer(tmp, p.layout, size, p.fps, p.quality, name) as writer:
        # Ball state.
        xy = _sprinkle(rng, np.empty((0, 2)), p.n_particles, (width_mm, height_mm), margin, sep)
        ids = np.arange(len(xy))
        next_id = len(xy)
        diam = p.particle_diameter_mm * np.exp(rng.normal(0, p.diameter_spread, len(xy)))
        bright = rng.uniform(0.85, 1.0, len(xy))
        # Touching pairs: each ball's partner (an index into the state arrays, -1: none). Without touching the
        # generator is not drawn from, so a recording of a seed stays what it was.
        mates = np.full(len(xy), -1, np.int64)
        if touching:
            _pair_up(rng, xy, diam, mates, np.arange(len(xy)), round(p.touching_fraction * len(xy) / 2), sep,
                     (width_mm, height_mm), margin)
        prev_xy = xy.copy()
        truth_rows: list[pd.DataFrame] = []
        plays_rows = []
        frame_no = 0
        n_fallen = 0
        n_collisions = 0
        exp_sub = 4

        def emit(positions_mm: np.ndarray, moving: bool, play: int, filename: str | None = None,
                 truth_mm: np.ndarray | None = None) -> None:
            """Render and write one frame; positions (n, s, 2) in mm of the balls (s sub-exposures)."""
            nonlocal frame_no
            vis = np.all((positions_mm[..., 0] >= 0) & (positions_mm[..., 0] <= width_mm)
                         & (positions_mm[..., 1] >= 0) & (positions_mm[..., 1] <= height_mm), axis=1)
            image = camera.render(positions_mm[vis, -1], rng=rng, exposure_xy_mm=positions_mm[vis],
                                  previous_xy_mm=prev_xy[vis], diameter_mm=diam[vis], brightness=bright[vis],
                                  ids=ids[vis])
            prev_xy[vis] = positions_mm[vis, -1]
            writer.write(image, filename)
            centre_mm = positions_mm[vis].mean(axis=1) if truth_mm is None else truth_mm[vis]
            centre_px = mm_to_px(h, centre_mm)
            n_vis = int(vis.sum())
            shadowed = (camera.light(centre_mm, diam[vis]).mean(axis=1) < SHADOWED_LIGHT if camera.look != "clean"
                        else np.zeros(n_vis, bool))
            truth_rows.append(pd.DataFrame({
                "frame": np.full(n_vis, frame_no, np.int64), "particle": ids[vis].astype(np.int64),
                "x_px": centre_px[:, 0], "y_px": centre_px[:, 1], "x_mm": centre_mm[:, 0], "y_mm": centre_mm[:, 1],
                "diameter_mm": diam[vis], "moving": np.full(n_vis, moving), "play": np.full(n_vis, play, np.int64),
                "touching": touching_mask(centre_mm, diam[vis]), "shadowed": shadowed}))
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
            if touching:
                # A touching pair moves as one (its first ball leads) and turns about its contact a little.
                lead = np.nonzero(mates > np.arange(len(mates)))[0]
                offset_start = np.zeros_like(xy)
                offset_start[mates[lead]] = xy[mates[lead]] - xy[lead]
                turn = rng.normal(0, 0.3, len(lead))
                c, s_ = np.cos(turn), np.sin(turn)
                o = offset_start[mates[lead]]
                end_xy[mates[lead]] = end_xy[lead] + np.column_stack([c * o[:, 0] - s_ * o[:, 1],
                                                                      s_ * o[:, 0] + c * o[:, 1]])
            on_plate = ((end_xy[:, 0] >= 0) & (end_xy[:, 0] <= width_mm) & (end_xy[:, 1] >= 0)
                        & (end_xy[:, 1] <= height_mm))
            if on_plate.sum() > 1:
                if touching:
                    index = np.cumsum(on_plate) - 1
                    sub_mates = np.where((mates >= 0) & on_plate[np.maximum(mates, 0)],
                                         index[np.maximum(mates, 0)], -1)[on_plate]
                    contact = np.zeros(len(xy))
                    has = mates >= 0
                    contact[has] = (diam[has] + diam[mates[has]]) / 2
                    separated = separate_balls(end_xy[on_plate], sep, mates=sub_mates, contact_mm=contact[on_plate])
                else:
                    separated = separate_balls(end_xy[on_plate], sep)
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
                if touching:
                    offset_end = np.zeros_like(xy)
                    offset_end[mates[lead]] = end_xy[mates[lead]] - end_xy[lead]
                    _follow_mates(path, mates, offset_start, offset_end, ease)
                    path[:, -1] = end_xy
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
            keep = ~gone
            # A ball whose partner is gone is alone; the partners of the rest are renumbered.
            new_index = np.cumsum(keep) - 1
            mates = np.where((mates >= 0) & keep[np.maximum(mates, 0)], new_index[np.maximum(mates, 0)], -1)[keep]
            xy, ids, diam, bright, prev_xy = xy[keep], ids[keep], diam[keep], bright[keep], prev_xy[keep]
            # Sprinkle fresh balls to top the plate up.
            new = _sprinkle(rng, xy, p.n_particles - len(xy), (width_mm, height_mm), margin, sep)
            if len(new):
                first_new = len(xy)
                xy = np.vstack([xy, new])
                ids = np.concatenate([ids, np.arange(next_id, next_id + len(new))])
                next_id += len(new)
                diam = np.concatenate([diam, p.particle_diameter_mm * np.exp(rng.normal(0, p.diameter_spread,
                                                                                        len(new)))])
                bright = np.concatenate([bright, rng.uniform(0.85, 1.0, len(new))])
                mates = np.concatenate([mates, np.full(len(new), -1, np.int64)])
                if touching:
                    # Top the touching balls up to their share of the plate from the fresh ones.
                    wanted = round((p.touching_fraction * len(xy) - int((mates >= 0).sum())) / 2)
                    _pair_up(rng, xy, diam, mates, np.arange(first_new, len(xy)), max(0, wanted), sep,
                             (width_mm, height_mm), margin)
                prev_xy = np.vstack([prev_xy, xy[first_new:]])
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
            "particle_polarity": p.polarity if p.look != "clean" else "bright",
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
        dust_px = camera.dust_xy_px
        pd.DataFrame({"dust": np.arange(len(dust_px), dtype=np.int64), "x_mm": camera.dust_xy_mm[:, 0],
                      "y_mm": camera.dust_xy_mm[:, 1], "x_px": dust_px[:, 0], "y_px": dust_px[:, 1],
                      "diameter_px": camera.dust_diameter_px, "brightness": camera.dust_level}).to_csv(
            tmp / DUST_FILE, index=False)
        truth_tracks = pd.concat(truth_rows, ignore_index=True)
        truth_tracks["recording"] = name
        prov = provenance("chladni synth-recording", asdict(p),
                          sources=[truth_source] if truth_source else None, upstream=[truth.provenance])
        write_parquet_table(truth_tracks[list(TRUTH_TRACKS.columns)], tmp / TRUTH_FILE,
                            table_metadata(TRUTH_TRACKS, plate_size_mm=(width_mm, height_mm), recording=info,
                                           provenance=prov))
    summary = {"n_frames": frame_no, "n_plays": len(order), "n_particles_total": int(next_id),
               "n_fallen": n_fallen, "n_collisions": n_collisions, "layout": p.layout, "px_per_mm": px_per_mm,
               "touching_share": float(truth_tracks["touching"].mean()) if len(truth_tracks) else 0.0,
               "shadowed_share": float(truth_tracks["shadowed"].mean()) if len(truth_tracks) else 0.0,
               "n_dust": len(camera.dust_xy_mm), "look": p.look}
    logger.info("synthetic recording %s: %s", out, summary)
    return summary

