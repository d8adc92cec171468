"""The synthetic camera: the clean look is the project's original renderer; the realistic look's statistics."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from chladni_models.plates.reference import reference_plate
from chladni_models.recordings.camera import SyntheticCamera
from chladni_models.recordings.clusters import cluster_frames, touching_mask
from chladni_models.recordings.synthetic import DUST_FILE, TRUTH_FILE, SynthRecordingParameters, synth_recording
from pipelines.cli import main

# SHA-256 of the raw uint8 frames (in order) and of the truth's original columns of a tiny clean recording, taken
# with the renderer as it was before SyntheticCamera existed (reference plate 0 on an 11-node grid, 3 notes; 25
# balls, one play per note, 96 px, seed 7). Exact equality of floating-point work: an upgrade of numpy or OpenCV
# that changes their rounding changes these too, and is the one reason to re-take them. The truth is hashed rounded
# to 1e-6 (px, mm): its last bits differ between CPUs (numpy's SIMD paths; an AMD EPYC without AVX-512 gave other
# bits than the machine the hashes were first taken on, with the same frames), and no value of it lies within 1e-10
# of a rounding boundary.
CLEAN_FRAMES = {"video": "c74b9df5365449086a32376680d3e46177bfc08b5d00569ec7ec9d90a6452020",
                "pairs": "25076937dbd6e69aa572d7a219d8d3f56d75d26f547210507c677369a67dd3f6"}
CLEAN_TRUTH = {"video": "d7d4e05fbea5cc9108dc88ceeb622faafb3965cc205e9660427d3ec1d66562d2",
               "pairs": "05412998e2299ac83a2a987a175b2dc32cdd9df96d2334e7802ad87101e51b1a"}
TRUTH_COLUMNS = ["frame", "particle", "x_px", "y_px", "x_mm", "y_mm", "diameter_mm", "moving", "play"]


@pytest.fixture(scope="module")
def plate():
    return reference_plate(0, grid=11, n_notes=3)


def _quiet_camera(look: str = "realistic", px_per_mm: float = 16.0, **options) -> SyntheticCamera:
    """An untilted camera without noise on a 10 mm view, exactly ``px_per_mm``."""
    view = 10.0
    frame = math.ceil((view + 2) * px_per_mm)
    lo = (frame - 1) / 2 - view * px_per_mm / 2
    hi = lo + view * px_per_mm
    corners = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]])
    options = {"read_noise_dn": 0.0, "shot_noise_gain": 0.0, "texture": 0.0, "gradient": 0.0, "vignetting": 0.0,
               **options}
    return SyntheticCamera(plate_size_mm=(view, view), frame_px=frame, particle_diameter_mm=0.6, look=look,
                           corners_px=corners, seed=3, **options)


def _ring_samples(image: np.ndarray, centre_px: np.ndarray, radius_px: float, n: int = 64) -> np.ndarray:
    """Bilinear samples of ``image`` on a circle, (n,) float, starting at angle 0 (x right), counter to y."""
    import cv2

    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x = (centre_px[0] + radius_px * np.cos(t)).astype(np.float32)
    y = (centre_px[1] + radius_px * np.sin(t)).astype(np.float32)
    return cv2.remap(image.astype(np.float32), x[None], y[None], cv2.INTER_LINEAR)[0]


def _uneven_angle(samples: np.ndarray) -> tuple[float, float]:
    """Angle (rad) and size (first harmonic over mean) of a ring's one-sided variation."""
    t = np.linspace(0, 2 * np.pi, len(samples), endpoint=False)
    c = np.mean(samples * np.cos(t)) * 2
    s = np.mean(samples * np.sin(t)) * 2
    return math.atan2(s, c), math.hypot(c, s) / np.mean(samples)


def _raw_frames(monkeypatch) -> list[bytes]:
    """Capture the uint8 frames synth_recording writes."""
    import chladni_models.recordings.synthetic as module

    frames: list[bytes] = []
    write = module._Writer.write

    def capture(self, image, filename=None):
        frames.append(np.ascontiguousarray(image).tobytes())
        return write(self, image, filename)

    monkeypatch.setattr(module._Writer, "write", capture)
    return frames


@pytest.mark.parametrize("layout", ["video", "pairs"])
def test_clean_look_is_the_original_renderer(plate, tmp_path, monkeypatch, layout):
    frames = _raw_frames(monkeypatch)
    synth_recording(plate, tmp_path / "rec", SynthRecordingParameters(n_particles=25, plays_per_note=1, size_px=96,
                                                                      layout=layout, seed=7, look="clean"),
                    progress=False)
    assert hashlib.sha256(b"".join(frames)).hexdigest() == CLEAN_FRAMES[layout]
    truth = pd.read_parquet(tmp_path / "rec" / TRUTH_FILE)
    values = np.ascontiguousarray(np.round(truth[TRUTH_COLUMNS].to_numpy(float), 6)).tobytes()
    assert hashlib.sha256(values).hexdigest() == CLEAN_TRUTH[layout]
    assert not truth["shadowed"].any()
    assert len(pd.read_csv(tmp_path / "rec" / DUST_FILE)) == 0


@pytest.mark.parametrize("px_per_mm", [10.0, 16.0])
def test_ring_has_a_darker_centre_at_the_measured_radius(px_per_mm):
    camera = _quiet_camera(px_per_mm=px_per_mm, uneven_mean=0.0, brightness_spread=0.0)
    image = camera.render(np.array([[5.0, 5.0]]), rng=np.random.default_rng(0)).astype(float)
    centre = camera.corners_px[0] + 5.0 * px_per_mm
    radius_px = 0.3 * px_per_mm
    radii = np.linspace(0, 1.3 * radius_px, 27)
    profile = np.array([_ring_samples(image, centre, r).mean() if r > 0 else image[round(centre[1]),
                                                                                     round(centre[0])]
                        for r in radii])
    plate_level = float(np.median(image))
    peak = int(np.argmax(profile))
    assert radii[peak] == pytest.approx(camera.options.ring_radius * radius_px, abs=0.15 * radius_px)
    # The centre is far darker than the ring, as on the real footage (it reflects the dark surroundings).
    assert profile[0] - plate_level < 0.25 * (profile[peak] - plate_level)
    assert profile[peak] > plate_level + 100
    # Outside the ball: the plate.
    assert profile[-1] == pytest.approx(plate_level, abs=10)


def test_uneven_side_turns_as_the_ball_rolls_and_stays_when_still():
    camera = _quiet_camera(uneven_mean=0.2, brightness_spread=0.0, exposure=0.0)
    rng = np.random.default_rng(0)
    ring_px = camera.options.ring_radius * 0.3 * camera.px_per_mm
    uneven = camera.ball_looks(np.arange(100))["uneven"]
    ball = int(np.argmax(uneven > 0.25))
    assert uneven[ball] > 0.25

    def angle_at(xy_mm, previous):
        image = camera.render(np.array([xy_mm]), rng=rng, previous_xy_mm=None if previous is None
                              else np.array([previous]), ids=np.array([ball]))
        centre = camera.corners_px[0] + np.asarray(xy_mm) * camera.px_per_mm
        return _uneven_angle(_ring_samples(image, centre, ring_px))

    a0, size0 = angle_at((5.0, 5.0), None)
    assert size0 == pytest.approx(uneven[ball], rel=0.15)
    a_still, _ = angle_at((5.0, 5.0), (5.0, 5.0))
    assert abs((a_still - a0 + np.pi) % (2 * np.pi) - np.pi) < 0.05
    # An eighth of a circumference rolled: the uneven side turns `roll_turns` eighths of a turn (either sense).
    step = np.pi * 0.6 / 8
    a1, _ = angle_at((5.0 + step, 5.0), (5.0, 5.0))
    turn = abs((a1 - a0 + np.pi) % (2 * np.pi) - np.pi)
    assert turn == pytest.approx(camera.options.roll_turns * 2 * np.pi / 8, abs=0.05)
    assert turn > 0.15


def test_dust_never_moves_and_is_as_bright_as_a_dim_ball(plate, tmp_path):
    folder = tmp_path / "rec"
    synth_recording(plate, folder, SynthRecordingParameters(n_particles=40, plays_per_note=1, size_px=400,
                                                            layout="images", seed=2, look="realistic", dust=8),
                    progress=False)
    dust = pd.read_csv(folder / DUST_FILE)
    assert len(dust) == 8
    assert list(dust.columns) == ["dust", "x_mm", "y_mm", "x_px", "y_px", "diameter_px", "brightness"]
    import cv2

    files = sorted((folder / "frames").glob("*.jpg"))
    frames = np.array([cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files], float)
    truth = pd.read_parquet(folder / TRUTH_FILE)
    ix, iy = np.round(dust["x_px"]).astype(int), np.round(dust["y_px"]).astype(int)
    free = [i for i in range(len(dust)) if np.hypot(truth["x_px"] - ix[i], truth["y_px"] - iy[i]).min() > 8]
    assert len(free) >= 4
    at_dust = frames[:, iy[free], ix[free]]
    plate_level = np.median(frames, axis=(1, 2))[:, None]
    # Bright over the plate in every frame, the same brightness throughout (only noise and JPEG change it).
    assert (at_dust - plate_level > 25).all()
    assert (at_dust.std(axis=0) < 6).all()


def test_touching_fraction_is_as_asked(plate, tmp_path):
    folder = tmp_path / "rec"
    summary = synth_recording(plate, folder, SynthRecordingParameters(n_particles=400, plays_per_note=2,
                                                                      size_px=256, seed=4, look="clean",
                                                                      touching_fraction=0.1, layout="pairs"),
                              progress=False)
    truth = pd.read_parquet(folder / TRUTH_FILE)
    share = truth.groupby("frame")["touching"].mean()
    assert share.median() == pytest.approx(0.1, abs=0.02)
    assert summary["touching_share"] == pytest.approx(0.1, abs=0.02)
    # The truth's flag is the geometry: balls flagged touching have a neighbour at contact, the rest do not.
    frame = truth[truth["frame"] == truth["frame"].max()]
    flag = touching_mask(frame[["x_mm", "y_mm"]].to_numpy(), frame["diameter_mm"].to_numpy())
    assert (flag == frame["touching"].to_numpy()).all()
    # Without touching, balls keep the 1.6-diameter separation.
    synth_recording(plate, tmp_path / "none", SynthRecordingParameters(n_particles=400, plays_per_note=1,
                                                                       size_px=256, seed=4, layout="pairs"),
                    progress=False)
    assert not pd.read_parquet(tmp_path / "none" / TRUTH_FILE)["touching"].any()


def test_touching_pairs_stay_in_contact_through_a_play(plate, tmp_path):
    folder = tmp_path / "rec"
    synth_recording(plate, folder, SynthRecordingParameters(n_particles=200, plays_per_note=1, size_px=256, seed=5,
                                                            look="clean", touching_fraction=0.2, reset_every=0),
                    progress=False)
    truth = pd.read_parquet(folder / TRUTH_FILE)
    first = truth[truth["frame"] == 0].set_index("particle")
    last = truth[truth["frame"] == truth["frame"].max()].set_index("particle")
    pairs = first.index[first["touching"]].intersection(last.index)
    assert len(pairs) > 20
    # Most balls touching at the start still touch after every play (a pair moves as one).
    assert last.loc[pairs, "touching"].mean() > 0.8


def test_same_seed_same_bytes_other_seed_other_frames(plate, tmp_path):
    def record(name: str, seed: int) -> bytes:
        folder = tmp_path / name
        synth_recording(plate, folder, SynthRecordingParameters(n_particles=30, plays_per_note=1, size_px=160,
                                                                layout="images", seed=seed, look="realistic",
                                                                touching_fraction=0.1, dust=5), progress=False)
        data = b"".join(f.read_bytes() for f in sorted((folder / "frames").glob("*.jpg")))
        truth = pd.read_parquet(folder / TRUTH_FILE).drop(columns="recording")
        return data + (folder / DUST_FILE).read_bytes() + truth.to_csv().encode()

    a = record("a", 1)
    assert a == record("b", 1)
    assert a != record("c", 2)


def test_shadowed_balls_in_a_dense_cluster():
    # Without the balls' own spread of brightness the shadows are what tells their peaks apart.
    clusters = cluster_frames((10.0, 16.0), n_frames=2, seed=1, brightness_spread=0.0)
    for scale, c in clusters.items():
        xy = c["xy_mm"]
        assert xy.shape == (2, 50, 2)
        assert c["frames"].shape[0] == 2
        assert c["px_per_mm"] == pytest.approx(scale)
        # Packed without overlap inside the 6 mm disc.
        from scipy.spatial import cKDTree

        for frame_xy in xy:
            d = cKDTree(frame_xy).query(frame_xy, 2)[0][:, 1]
            assert d.min() > 0.6 * 0.999
            assert np.hypot(*(frame_xy - frame_xy.mean(axis=0)).T).max() < 3.0
        assert c["touching"].mean() > 0.8
        assert c["shadowed"].mean() > 0.5
        # Shadowed balls are dimmer: their rings' brightest pixel against the free balls'.
        frame = c["frames"][0].astype(float)
        peaks = np.array([frame[int(y) - 2:int(y) + 3, int(x) - 2:int(x) + 3].max() for x, y in c["xy_px"][0]])
        lit = c["light"][0]
        dim, bright = lit < np.quantile(lit, 0.25), lit > np.quantile(lit, 0.75)
        assert np.median(peaks[dim]) < 0.92 * np.median(peaks[bright])
    # Same seed, same frames.
    again = cluster_frames((10.0,), n_frames=2, seed=1, brightness_spread=0.0)
    assert np.array_equal(again[10.0]["frames"], clusters[10.0]["frames"])


def test_dark_polarity_draws_dark_balls_on_a_bright_plate():
    camera = _quiet_camera(polarity="dark")
    image = camera.render(np.array([[5.0, 5.0]]), rng=np.random.default_rng(0)).astype(float)
    centre = camera.corners_px[0] + 5.0 * camera.px_per_mm
    inside = _ring_samples(image, centre, 0.15 * camera.px_per_mm).mean()
    assert np.median(image) > 100
    assert inside < 0.5 * np.median(image)


def test_both_camera_scales_draw_balls_of_the_right_size():
    for px_per_mm in (10.0, 16.0):
        camera = _quiet_camera(px_per_mm=px_per_mm, uneven_mean=0.0)
        image = camera.render(np.array([[5.0, 5.0]]), rng=np.random.default_rng(0)).astype(float)
        bright = image > np.median(image) + 20
        _ys, xs = np.nonzero(bright)
        width = xs.max() - xs.min() + 1
        # The ring's bright part spans most of the ball's 0.6 mm.
        assert 0.55 * 0.6 * px_per_mm <= width <= 1.05 * 0.6 * px_per_mm


def _cli(*args: str) -> int:
    return main(["synth-recording", *args])


def test_cli_look_options(tmp_path, capsys):
    truth = tmp_path / "plate.parquet"
    reference_plate(0, grid=11, n_notes=2).write(truth)
    out = tmp_path / "rec"
    assert _cli("--truth", str(truth), "--out", str(out), "--particles", "20", "--plays-per-note", "1",
                "--px-per-mm", "3", "--look", "realistic", "--touching-fraction", "0.1", "--dust", "4",
                "--polarity", "dark", "--layout", "pairs") == 0
    line = capsys.readouterr().out
    assert "realistic look" in line and "4 dust specks" in line
    import json

    info = json.loads((out / "recording.json").read_text())
    assert info["particle_polarity"] == "dark"
    corners = np.array(list(info["corners_px"].values()))
    assert np.linalg.norm(corners[1] - corners[0]) / 50 == pytest.approx(3.0, rel=0.05)
    assert len(pd.read_csv(out / DUST_FILE)) == 4


@pytest.mark.parametrize("args, message", [
    (["--touching-fraction", "0.8"], "--touching-fraction must be 0-0.5"),
    (["--touching-fraction", "nan"], "--touching-fraction must be 0-0.5"),
    (["--px-per-mm", "0"], "--px-per-mm must be 1-100"),
    (["--px-per-mm", "200"], "--px-per-mm must be 1-100"),
    (["--dust", "-1"], "--dust must be at least 0"),
    (["--look", "clean", "--dust", "3"], "--dust needs --look realistic"),
    (["--look", "clean", "--polarity", "dark"], "--polarity dark needs --look realistic"),
])
def test_cli_bad_look_options_are_one_line_errors(tmp_path, capsys, args, message):
    truth = tmp_path / "plate.parquet"
    reference_plate(0, grid=11, n_notes=2).write(truth)
    out = tmp_path / "rec"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    assert _cli("--truth", str(truth), "--out", str(out), "--force", *args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert (out / "keep.txt").read_text() == "old"


def test_cli_unknown_look_and_both_scales_are_refused(tmp_path, capsys):
    for args in (["--look", "fancy"], ["--size", "256", "--px-per-mm", "5"], ["--polarity", "grey"]):
        with pytest.raises(SystemExit) as exit_info:
            _cli("--truth", "x.parquet", "--out", str(tmp_path / "r"), *args)
        assert exit_info.value.code == 2
        assert not (tmp_path / "r").exists()
    capsys.readouterr()


def test_camera_refuses_bad_options():
    with pytest.raises(ValueError, match="look"):
        SyntheticCamera(plate_size_mm=(50, 50), frame_px=64, particle_diameter_mm=0.6, look="shiny")
    with pytest.raises(TypeError, match="unknown look options: sparkle"):
        SyntheticCamera(plate_size_mm=(50, 50), frame_px=64, particle_diameter_mm=0.6, sparkle=1)
    with pytest.raises(ValueError, match="polarity"):
        SyntheticCamera(plate_size_mm=(50, 50), frame_px=64, particle_diameter_mm=0.6, look="realistic",
                        polarity="grey")


def test_camera_renders_what_it_is_given_at_its_corners():
    corners = np.array([[10.0, 12.0], [110.0, 10.0], [112.0, 108.0], [8.0, 110.0]])
    camera = SyntheticCamera(plate_size_mm=(20, 20), frame_px=128, particle_diameter_mm=0.6, look="clean",
                             corners_px=corners, read_noise_dn=0, shot_noise_gain=0)
    assert np.array_equal(camera.corners_px, corners)
    empty = camera.render(np.empty((0, 2)), rng=np.random.default_rng(0))
    one = camera.render(np.array([[10.0, 10.0]]), rng=np.random.default_rng(0))
    diff = np.abs(one.astype(int) - empty.astype(int))
    ys, xs = np.nonzero(diff > 10)
    assert abs(xs.mean() - 60) < 2 and abs(ys.mean() - 60) < 2
    assert empty.shape == (128, 128) and empty.dtype == np.uint8


def test_real_footage_statistics_match_the_defaults():
    """The shared real footage (skipped without it): the measurement the defaults are calibrated to."""
    gif = Path(__file__).resolve().parents[3] / "shared" / "real_footage" / "assembly_experiment.gif"
    if not gif.exists():
        pytest.skip(f"real footage not available at {gif}")
    pytest.importorskip("PIL")
    import importlib.util

    spec = importlib.util.spec_from_file_location("camera_stats", Path(__file__).resolve().parents[2]
                                                  / "benchmarks" / "camera_stats.py")
    stats = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stats)
    frames, masks = stats.load_gif(gif)
    from scipy.spatial import cKDTree

    # Isolated balls of three frames without the field's arrows drawn over them (the first two and the last):
    # their rings have a dark centre, the measured radius and unevenness.
    fits = []
    for k in (0, 1, len(frames) - 1):
        xy, _, _ = stats.candidates(frames[k], masks[k], 6.0)
        alone = np.array([len(v) == 1 for v in cKDTree(xy).query_ball_point(xy, 13.0)])
        fits += [r for r in (stats.fit_ring(frames[k], p, 6.0) for p in xy[alone]) if r is not None]
    assert len(fits) > 30
    uneven = np.array([r["uneven"] for r in fits])
    radius = np.median([r["ring_radius_px"] for r in fits])
    assert 0.12 < np.median(uneven) < 0.25
    assert 1.6 < radius < 2.3
    profiles = np.nanmean([stats.radial_profile(frames[0], r["x"], r["y"], r["background"], 5.0) / r["peak"]
                           for r in fits[:20]], axis=0)
    assert profiles[0] < 0.3 * np.nanmax(profiles)
