"""The live tracker on frames of the synthetic camera: positions in mm, identities, unseen and lost particles."""

from __future__ import annotations

import numpy as np
import pytest

from chladni_models.recordings.camera import SyntheticCamera
from chladni_models.rig import LiveTracker


@pytest.fixture(scope="module")
def camera() -> SyntheticCamera:
    return SyntheticCamera(plate_size_mm=(50.0, 50.0), frame_px=384, particle_diameter_mm=0.6, look="realistic",
                           seed=5)


def tracker_for(camera: SyntheticCamera, **options) -> LiveTracker:
    return LiveTracker(camera.corners_px, (50.0, 50.0), 0.6, **options)


def test_positions_in_mm_through_the_tilted_homography(camera):
    rng = np.random.default_rng(0)
    xy = np.array([[10.0, 10.0], [40.0, 10.0], [25.0, 37.0]])
    tracker = tracker_for(camera)
    state = tracker.start(camera.render(xy, rng=rng), xy + 0.5)
    assert state.seen.all() and not state.lost.any() and not state.off_plate.any()
    # 0.05 mm is 0.4 px at this scale; the arrival tolerance is 1.5 mm.
    np.testing.assert_allclose(state.xy_mm, xy, atol=0.05)
    assert tracker.tuned and tracker.params.threshold > 0


def test_identities_follow_the_particles_by_optimal_assignment(camera):
    rng = np.random.default_rng(1)
    xy = np.array([[20.0, 20.0], [21.5, 20.0]])
    tracker = tracker_for(camera)
    tracker.start(camera.render(xy, rng=rng), xy)
    # Both move right by 1.2 mm: particle 0 ends nearer particle 1's old place than its own, so nearest-neighbour
    # matching of particle 1 first would steal it; the assignment of least total squared distance does not.
    moved = xy + np.array([1.2, 0.0])
    state = tracker.update(camera.render(moved, rng=rng))
    np.testing.assert_allclose(state.xy_mm, moved, atol=0.05)
    # Crossing order in the frame's detections does not matter either.
    swapped = moved[::-1] + np.array([[0.3, 0.2], [0.3, -0.2]])
    state = tracker.update(camera.render(swapped, rng=rng))
    np.testing.assert_allclose(state.xy_mm, swapped[::-1], atol=0.05)


def test_unseen_particle_keeps_its_last_position_and_is_lost_after_n_frames(camera):
    rng = np.random.default_rng(2)
    xy = np.array([[10.0, 30.0], [35.0, 30.0]])
    tracker = tracker_for(camera, max_lost_frames=3)
    tracker.start(camera.render(xy, rng=rng), xy)
    states = [tracker.update(camera.render(xy[:1], rng=rng)) for _ in range(3)]  # particle 1 gone
    assert [s.seen.tolist() for s in states] == [[True, False]] * 3
    assert [s.missed[1] for s in states] == [1, 2, 3]
    assert [s.lost[1] for s in states] == [False, False, True]
    np.testing.assert_allclose(states[-1].xy_mm[1], states[0].xy_mm[1])
    np.testing.assert_allclose(states[-1].xy_mm[1], xy[1], atol=0.05)
    back = tracker.update(camera.render(xy, rng=rng))
    assert back.seen.all() and back.missed.tolist() == [0, 0] and not back.lost.any()


def test_a_ball_beyond_the_gate_is_not_the_particle(camera):
    rng = np.random.default_rng(3)
    xy = np.array([[25.0, 25.0]])
    tracker = tracker_for(camera, gate_mm=2.0)
    tracker.start(camera.render(xy, rng=rng), xy)
    state = tracker.update(camera.render(xy + np.array([3.0, 0.0]), rng=rng))
    assert not state.seen[0]
    np.testing.assert_allclose(state.xy_mm, xy, atol=0.05)
    state = tracker.update(camera.render(xy + np.array([1.5, 0.0]), rng=rng))
    assert state.seen[0]
    np.testing.assert_allclose(state.xy_mm, xy + np.array([1.5, 0.0]), atol=0.05)


def test_a_particle_seen_off_the_plate_is_flagged(camera):
    rng = np.random.default_rng(4)
    xy = np.array([[0.5, 25.0]])
    tracker = tracker_for(camera)
    tracker.start(camera.render(xy, rng=rng), xy)
    state = tracker.update(camera.render([[-0.2, 25.0]], rng=rng))
    assert state.seen[0] and state.off_plate[0]
    assert state.xy_mm[0, 0] < 0


def test_the_window_holds_the_gate_around_every_particle(camera):
    tracker = tracker_for(camera, gate_mm=5.0)
    rows, cols = tracker.window((384, 384), np.array([[25.0, 25.0]]))
    height, width = rows.stop - rows.start, cols.stop - cols.start
    span_px = 2 * (5.0 + 0.6) * tracker.px_per_mm
    assert span_px < width < span_px + 2 * tracker._margin_px + 8 and span_px < height < 384 / 2
    full = tracker.window((384, 384), None)
    assert full[1].stop - full[1].start > 0.85 * 384


def test_tuning_raises_the_thresholds_above_the_texture(camera):
    rng = np.random.default_rng(6)
    xy = np.array([[15.0, 15.0]])
    frame = camera.render(xy, rng=rng)
    tracker = tracker_for(camera)
    tracker.calibrate([frame])
    before = tracker.params.threshold
    factor = tracker.tune(frame, xy, 0.6)
    assert factor >= 1 and tracker.params.threshold == pytest.approx(before * factor)
    # Still found after tuning, in frames with new noise.
    tracker.start(frame, xy)
    for _ in range(5):
        assert tracker.update(camera.render(xy, rng=rng)).seen.all()


def test_bad_options():
    corners = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
    with pytest.raises(ValueError, match="max_lost_frames"):
        LiveTracker(corners, (50.0, 50.0), 0.6, max_lost_frames=0)
    with pytest.raises(ValueError, match="gate_mm"):
        LiveTracker(corners, (50.0, 50.0), 0.6, gate_mm=0.0)
    with pytest.raises(RuntimeError, match="start the tracker"):
        LiveTracker(corners, (50.0, 50.0), 0.6).update(np.zeros((100, 100), np.uint8))


def blobs_frame(xy_mm: np.ndarray, brightness: list[float], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 384 px frame of a 50 mm plate (square, untilted) with Gaussian balls of 0.6 mm of the given peak
    brightness (0-1 of 200 grey levels) on a noisy background; returns the frame and its corners."""
    px_per_mm = 384 / 50.0
    yy, xx = np.mgrid[0:384, 0:384].astype(float)
    image = 20.0 + np.random.default_rng(seed).normal(0.0, 2.0, (384, 384))
    sigma_px = 0.6 * px_per_mm / 4
    for (x, y), b in zip(np.asarray(xy_mm) * px_per_mm, brightness, strict=True):
        image += 200.0 * b * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma_px ** 2))
    corners = np.array([[0.0, 0.0], [384.0, 0.0], [384.0, 384.0], [0.0, 384.0]])
    return np.clip(image, 0, 255).astype(np.uint8), corners


def test_a_ball_dimmer_than_the_calibration_finds_is_found_at_the_start():
    xy = np.array([[10.0, 10.0], [25.0, 25.0], [40.0, 40.0]])
    frame, corners = blobs_frame(xy, [0.3, 1.0, 1.0])
    tracker = LiveTracker(corners, (50.0, 50.0), 0.6)
    tracker.calibrate([frame])
    # The calibration's thresholds are set by the two bright balls: the dim one is below them.
    assert len(tracker.detect(frame)) == 2
    state = tracker.start(frame, xy)
    assert state.seen.all()
    np.testing.assert_allclose(state.xy_mm, xy, atol=0.1)


def test_a_ball_that_dims_in_one_frame_is_looked_for_at_half_the_thresholds():
    xy = np.array([[10.0, 10.0], [25.0, 25.0], [40.0, 40.0]])
    frame, corners = blobs_frame(xy, [1.0, 1.0, 1.0])
    tracker = LiveTracker(corners, (50.0, 50.0), 0.6)
    tracker.start(frame, xy)
    moved = xy + np.array([1.0, 0.5])
    dim, _ = blobs_frame(moved, [0.3, 1.0, 1.0], seed=1)
    assert len(tracker.detect(dim, tracker.xy_mm)) == 2  # not at the tracker's thresholds
    state = tracker.update(dim)
    assert state.seen.all() and (state.missed == 0).all()
    np.testing.assert_allclose(state.xy_mm, moved, atol=0.1)
    # Gone altogether, it is missed (and keeps its last position), while the others are followed.
    gone, _ = blobs_frame(moved + 0.5, [0.0, 1.0, 1.0], seed=2)
    state = tracker.update(gone)
    assert state.seen.tolist() == [False, True, True] and state.missed.tolist() == [1, 0, 0]
    np.testing.assert_allclose(state.xy_mm[0], moved[0], atol=0.1)
