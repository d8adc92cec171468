"""Locating balls by their geometry: rings with an uneven brightness, dust, touching balls, clusters, real footage.

The frames here come from a small ring renderer of this file (bright ring, darker centre, a one-sided
unevenness of 16-37 % at a random angle, 2-3 px dust specks as bright as a dim ball, touching pairs), from the
realistic look of :class:`chladni_models.recordings.camera.SyntheticCamera`, and from the shared real footage (skipped
when ``../shared`` is absent).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from chladni_models.tracking import DetectionParameters, calibrate, detect_frame
from chladni_models.tracking.rings import RingRefiner, learn_profile, profile_shape

REAL_GIF = Path(__file__).resolve().parents[3] / "shared" / "real_footage" / "assembly_experiment.gif"


def _render(xy: np.ndarray, d_px: float, size: int, rng: np.random.Generator, *, dust: np.ndarray | None = None,
            dark: bool = False, disc: bool = False, uneven: tuple[float, float] = (0.16, 0.37)) -> np.ndarray:
    """Rings (or filled discs) at sub-pixel ``xy`` (px) on a dark plate with a gradient, 4x supersampled."""
    ss = 4
    yy, xx = np.mgrid[0:size, 0:size]
    image = 18.0 + 6.0 * xx / size + 3.0 * yy / size
    r_ball = d_px / 2
    half = int(np.ceil(r_ball + 2))
    k = -half - 0.5 + (np.arange((2 * half + 1) * ss) + 0.5) / ss
    amp = rng.uniform(120, 190, len(xy))
    eps = rng.uniform(*uneven, len(xy))
    phase = rng.uniform(0, 2 * np.pi, len(xy))
    for (x, y), a, e, ph in zip(xy, amp, eps, phase, strict=True):
        ix, iy = round(x), round(y)
        gx, gy = ix + k[None, :] - x, iy + k[:, None] - y
        r = np.hypot(gx, gy)
        inside = np.clip((r_ball - r) * ss + 0.5, 0, 1)
        if disc:
            value = inside * (0.7 + 0.3 * np.sqrt(np.clip(1 - (r / r_ball) ** 2, 0, 1)))
        else:
            value = inside * (np.exp(-0.5 * ((r - 0.72 * r_ball) / (0.2 * r_ball)) ** 2) + 0.3 * (r < 0.72 * r_ball))
        value = value * a * (1 + e * np.cos(np.arctan2(gy, gx) - ph))
        patch = value.reshape(2 * half + 1, ss, 2 * half + 1, ss).mean(axis=(1, 3))
        sl = (slice(iy - half, iy + half + 1), slice(ix - half, ix + half + 1))
        image[sl] = np.maximum(image[sl], 18.0 + patch)
    for x, y in (dust if dust is not None else np.empty((0, 2))):
        image += 90.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 0.8**2))
    image += rng.normal(0, 2.0, image.shape)
    if dark:
        image = 255.0 - image
    return np.clip(image, 0, 255).astype(np.uint8)


def _scene(d_px: float, seed: int, *, size: int = 360, n: int = 110, touching: int = 10, n_dust: int = 10,
           **kw) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Balls at least 2.2 diameters apart plus ``touching`` partners one diameter from the first balls, dust.

    Returns the frame, the ball positions (px), a mask of the balls that touch another, and the dust positions.
    """
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(16, size - 16, 2)
        if all(np.hypot(*(p - q)) > 2.2 * d_px for q in pts):
            pts.append(p)
    xy = np.array(pts)
    angle = rng.uniform(0, 2 * np.pi, touching)
    partners = xy[:touching] + d_px * np.column_stack([np.cos(angle), np.sin(angle)])
    xy = np.vstack([xy, partners])
    touch = np.zeros(len(xy), bool)
    touch[:touching] = touch[n:] = True
    tree = cKDTree(xy)
    dust = []
    while len(dust) < n_dust:
        p = rng.uniform(16, size - 16, 2)
        if tree.query(p)[0] > 1.5 * d_px:
            dust.append(p)
    dust = np.array(dust)
    return _render(xy, d_px, size, rng, dust=dust, **kw), xy, touch, dust


def _match(found: pd.DataFrame, xy: np.ndarray, d_px: float) -> tuple[np.ndarray, np.ndarray, int]:
    fxy = found[["x_px", "y_px"]].to_numpy()
    d, i = cKDTree(fxy).query(xy)
    ok = d < d_px / 2
    return ok, fxy[i] - xy, len(fxy) - len(np.unique(i[ok]))


@pytest.mark.parametrize("d_px", [6.0, 9.6])
def test_rings_are_located_by_their_geometry(d_px):
    """10 and 16 px/mm: every ball once (a ring gives one candidate), none at dust, uneven rings to 0.05 px."""
    frame, _, _, _ = _scene(d_px, 0)
    p = calibrate([frame], DetectionParameters(diameter_px=d_px))
    assert p.geometry
    shape = profile_shape(np.asarray(p.fine_profile), d_px)
    assert shape["ring"] and abs(shape["edge_px"] - 0.45 * d_px) < 0.6
    for seed in (1, 2):
        frame, xy, touch, dust = _scene(d_px, seed)
        found = detect_frame(frame, p)
        ok, err, false = _match(found, xy, d_px)
        assert ok.all() and false == 0
        assert cKDTree(found[["x_px", "y_px"]].to_numpy()).query(dust)[0].min() > 2.0
        e = np.hypot(*err.T)
        assert np.sqrt(np.mean(e[~touch] ** 2)) <= 0.05  # px, against 0.1-0.2 px for a centroid of these rings
        assert np.percentile(e[~touch], 99) <= 0.1
        assert np.sqrt(np.mean(e[touch] ** 2)) <= 0.08


def test_uneven_brightness_does_not_move_the_centre():
    """The same ring with its bright side turned to four angles: the located centre stays put."""
    d_px = 9.6
    frame, _, _, _ = _scene(d_px, 0, n_dust=0)
    p = calibrate([frame], DetectionParameters(diameter_px=d_px))
    xy = np.array([[40.3, 40.7]])
    found = []
    for k in range(4):
        rng = np.random.default_rng(k)
        found.append(detect_frame(_render(xy, d_px, 80, rng, uneven=(0.37, 0.37)), p)[["x_px", "y_px"]].to_numpy())
    found = np.vstack(found)
    assert len(found) == 4
    assert np.hypot(*(found - xy).T).max() <= 0.06  # px


def test_dark_rings_on_a_bright_plate():
    d_px = 8.0
    frame, _, _, _ = _scene(d_px, 0, dark=True)
    p = calibrate([frame], DetectionParameters(diameter_px=d_px, dark=True))
    assert p.geometry
    frame, xy, touch, _ = _scene(d_px, 3, dark=True)
    ok, err, false = _match(detect_frame(frame, p), xy, d_px)
    assert ok.mean() >= 0.99 and false == 0
    assert np.sqrt(np.mean(np.hypot(*err[ok & ~touch].T) ** 2)) <= 0.05


def test_filled_discs_keep_the_centroid():
    """Filled discs are located by their intensity centroid (more precise for them): no profile is kept."""
    d_px = 9.6
    frame, _, _, _ = _scene(d_px, 0, disc=True, n_dust=0)
    p = calibrate([frame], DetectionParameters(diameter_px=d_px))
    assert not p.geometry and p.locate == "centroid"
    frame, xy, _, _ = _scene(d_px, 1, disc=True, n_dust=0, touching=0)
    ok, _, false = _match(detect_frame(frame, p), xy, d_px)
    assert ok.mean() >= 0.99 and false == 0


def test_refiner_recovers_a_known_offset():
    """The ray fit alone, on noise-free rings at known sub-pixel offsets."""
    d_px = 8.0
    rng = np.random.default_rng(0)
    offsets = np.array([[0.3, 0.0], [0.0, 0.45], [0.2, -0.35], [-0.4, 0.1]])
    centres = np.array([[30, 30], [60, 30], [30, 60], [60, 60]], float)
    frame = _render(centres + offsets, d_px, 96, rng, uneven=(0.0, 0.0)).astype(np.float32) - 18.0
    half = 12
    k = np.arange(-half, half + 1)
    iy, ix = centres[:, 1].astype(int), centres[:, 0].astype(int)
    patches = frame[iy[:, None, None] + k[None, :, None], ix[:, None, None] + k[None, None, :]]
    profile = learn_profile(patches, offsets[:, 0], offsets[:, 1], d_px)
    out = RingRefiner(profile, d_px).refine_patches(patches)
    np.testing.assert_allclose(np.column_stack([out["dx"], out["dy"]]), offsets, atol=0.03)
    assert (out["score"] > 0.95).all()


def _packed(rng: np.random.Generator, centre: np.ndarray, n: int = 50, a: float = 0.62) -> np.ndarray:
    k = np.arange(-12, 13)
    i, j = np.meshgrid(k, k)
    lattice = np.column_stack([(i + 0.5 * j).ravel() * a, (j * np.sqrt(3) / 2).ravel() * a])
    lattice = lattice + rng.uniform(-a / 2, a / 2, 2)
    return centre + lattice[np.argsort(np.hypot(*lattice.T))[:n]]


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_dense_cluster_of_the_realistic_camera():
    """50 balls packed in a 6 mm disc, shadowed by their neighbours, at 16 px/mm."""
    from chladni_models.recordings.camera import SyntheticCamera
    from chladni_models.recordings.homography import mm_to_px

    cam = SyntheticCamera(plate_size_mm=(50.0, 50.0), frame_px=930, particle_diameter_mm=0.6, look="realistic",
                          seed=0)
    rng = np.random.default_rng(0)
    spread = np.array([[x, y] for x in np.arange(6, 45, 2.5) for y in np.arange(6, 45, 2.5)])
    p = calibrate([cam.render(spread, rng=rng)], DetectionParameters(diameter_px=0.6 * cam.px_per_mm))
    assert p.geometry
    xy = _packed(rng, np.array([25.0, 25.0]))
    found = detect_frame(cam.render(xy, rng=rng), p)
    truth = mm_to_px(cam.homography_px_to_mm, xy)
    ok, err, false = _match(found, truth, 0.6 * cam.px_per_mm)
    assert ok.mean() >= 0.96 and false == 0
    assert np.sqrt(np.mean(np.hypot(*err[ok].T) ** 2)) / cam.px_per_mm <= 0.01  # mm


@pytest.mark.filterwarnings("error::RuntimeWarning")  # e.g. the square root of a negative mass on an empty gap
def test_realistic_recording_end_to_end(tmp_path):
    """track + samples on a small realistic recording at 10 px/mm with touching balls and dust."""
    from chladni_models.fitting.samples import displacement_errors, samples_from_recording
    from chladni_models.plates.reference import reference_plate
    from chladni_models.recordings.folder import open_recording
    from chladni_models.recordings.synthetic import TRUTH_FILE, SynthRecordingParameters, synth_recording
    from chladni_models.tracking import track

    folder = tmp_path / "realistic"
    synth_recording(reference_plate(0, grid=26, n_notes=4), folder,
                    SynthRecordingParameters(n_particles=40, plays_per_note=1, size_px=582, seed=2,
                                             look="realistic", touching_fraction=0.05), progress=False)
    rec = open_recording(folder)
    tracks, meta = track(rec, progress=False)
    assert meta["detection"]["locate"] == "auto" and meta["detection"]["profile"]
    truth = pd.read_parquet(folder / TRUTH_FILE)
    # One detection per ball in (nearly) every frame: the video's flat, noise-free background once gave
    # thousands of candidates, thresholds learnt from them a hundredth of the balls', and 70 false detections
    # per frame around the balls and at dust (a few of them linked into spurious samples).
    extra = tracks.groupby("frame").size() - truth.groupby("frame").size()
    assert extra.abs().max() <= 2 and (extra == 0).mean() >= 0.95
    samples, _ = samples_from_recording(tracks, rec)
    true_samples, _ = samples_from_recording(truth, rec, average_rest=False)
    err = displacement_errors(samples, true_samples, match_radius_mm=0.05)
    assert len(samples) >= 0.98 * len(true_samples)
    assert np.isfinite(err).all()  # no spurious sample (dust is never a ball)
    assert np.mean(err <= 0.01) >= 0.95


def _real_frames() -> list[np.ndarray]:
    from chladni_models.tracking.footage import overlay_free_frames

    # The plate's square; the logo and the playback speed are outside it.
    return [frame[:, 130:468] for frame in overlay_free_frames(REAL_GIF)]


def test_overlay_free_frames_of_a_bad_file(tmp_path):
    from chladni_models.core.errors import InputError
    from chladni_models.tracking.footage import overlay_free_frames

    bad = tmp_path / "clip.gif"
    bad.write_bytes(b"GIF89a not really")
    with pytest.raises(InputError, match="clip.gif"):
        overlay_free_frames(bad)


@pytest.mark.skipif(not REAL_GIF.exists(), reason="../shared/real_footage is absent")
def test_real_footage_ring_profile_and_counts():
    frames = _real_frames()
    p = calibrate([frames[0], frames[len(frames) // 2], frames[-1]], DetectionParameters(diameter_px=6.0))
    assert p.geometry and profile_shape(np.asarray(p.fine_profile), 6.0)["ring"]
    counts = []
    positions = []
    for image in frames:
        found = detect_frame(image, p)
        counts.append(len(found))
        positions.append(found[["x_px", "y_px"]].to_numpy())
    # About 100 balls, some hidden under the overlays; the spread-out first frames are the most complete.
    assert 60 <= np.median(counts[:7]) <= 110
    # A dust speck would be detected at one place in every frame while the balls assemble: nothing is.
    first = positions[0]
    present = np.zeros(len(first))
    for xy in positions:
        present += cKDTree(xy).query(first)[0] < 0.5 if len(xy) else 0
    assert (present >= len(frames)).sum() == 0


def _grid_balls(n_side: int = 4, pitch_px: float = 20.0) -> np.ndarray:
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side))
    return np.column_stack([i.ravel(), j.ravel()]).astype(float) * pitch_px + 30.0


def test_ball_counts_through_an_overlay():
    from chladni_models.tracking.footage import ball_counts

    balls = _grid_balls()
    shape = (140, 140)
    detections, overlays = [], []
    hidden_ball = 5
    for k in range(6):
        # A play between frames 2 and 3 moves every ball 4 px right (the hidden one with them).
        xy = balls + np.array([4.0 * (k >= 3), 0.0])
        mask = np.zeros(shape, bool)
        seen = np.ones(len(xy), bool)
        if 2 <= k <= 4:
            x, y = np.round(xy[hidden_ball]).astype(int)
            mask[y - 2:y + 3, x - 4:x + 5] = True  # a bar over most of the ball (6 px across)
            seen[hidden_ball] = False
        if k == 4:
            seen[0] = False  # missed, not under an overlay: not counted
        detections.append(xy[seen])
        overlays.append(mask)
    counts = ball_counts(detections, overlays, 6.0)
    assert counts["seen"].tolist() == [16, 16, 15, 15, 14, 16]
    assert counts["hidden"].tolist() == [0, 0, 1, 1, 1, 0]
    assert counts["balls"].tolist() == [16, 16, 16, 16, 15, 16]


def test_ball_counts_from_where_a_ball_comes_out():
    from chladni_models.tracking.footage import ball_counts

    balls = _grid_balls()
    shape = (140, 140)
    mask = np.zeros(shape, bool)
    x, y = np.round(balls[3]).astype(int)
    mask[y - 3:y + 4, x - 3:x + 4] = True
    detections = [np.delete(balls, 3, axis=0)] * 3 + [balls] * 2
    overlays = [mask] * 3 + [np.zeros(shape, bool)] * 2
    counts = ball_counts(detections, overlays, 6.0)
    # Under the overlay from the first frame: known from the frames after it comes out, and counted once.
    assert counts["balls"].tolist() == [16] * 5 and counts["hidden"].tolist() == [1, 1, 1, 0, 0]
    # Half a disc is the rule: a corner of the overlay over the ball does not hide it.
    corner = np.zeros(shape, bool)
    corner[y + 2:y + 4, x + 2:x + 4] = True
    counts = ball_counts(detections[:3] + detections[3:], [corner] * 3 + overlays[3:], 6.0)
    assert counts["hidden"].tolist() == [0] * 5
    with pytest.raises(ValueError, match="overlays"):
        ball_counts(detections, overlays[:2], 6.0)


@pytest.mark.skipif(not REAL_GIF.exists(), reason="../shared/real_footage is absent")
def test_real_footage_counts_through_the_overlays():
    from chladni_models.tracking.footage import ball_counts, read_footage

    frames, overlays = read_footage(REAL_GIF)
    frames = [f[:, 130:468] for f in frames]
    overlays = [m[:, 130:468] for m in overlays]
    p = calibrate([frames[0], frames[len(frames) // 2], frames[-1]], DetectionParameters(diameter_px=6.0))
    found = [detect_frame(f, p)[["x_px", "y_px"]].to_numpy() for f in frames]
    # Frames 132 and 133 show the same balls, with the outline of the shape and without any overlay.
    with_outline, without = found[132], found[133]
    assert (overlays[132].sum() > 1000) and not overlays[133].any()
    assert (cKDTree(without).query(with_outline)[0] < 1.5).all()  # nothing false next to the outline
    assert (cKDTree(with_outline).query(without)[0] < 1.5).mean() >= 0.8  # most balls next to it kept
    counts = ball_counts(found, overlays, 6.0)
    assert abs(int(counts["balls"][132]) - len(without)) <= 2  # the balls under the outline counted
    balls = counts["balls"].to_numpy()
    assert balls.min() >= 0.85 * np.median(balls) and balls.max() <= 1.15 * np.median(balls)
    assert counts["seen"].min() < 0.75 * np.median(balls)  # what the overlays hide
