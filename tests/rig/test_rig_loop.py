"""The closed loop on the virtual rig: reset and play through the camera and the tracker, the session recording
(incremental, crash-safe, refittable with ``chladni fit-video``), the safety rules, homing on a real-style rig, and
training through ``PlateEnv(rig=open_rig(...))``."""

from __future__ import annotations

import csv

import numpy as np
import pandas as pd
import pytest
from test_rig_support import rig_doc, write_rig

from chladni_models.core.errors import InputError
from chladni_models.recordings.folder import open_recording
from chladni_models.rig import (
    TRACKER_COLUMNS,
    CameraRig,
    VirtualRig,
    open_rig,
    read_rig_config,
    repair_session,
)
from chladni_models.rig.virtual import VirtualCamera, VirtualOutput, VirtualPlate
from chladni_models.simulation.env import PlateEnv, Rig


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    return read_rig_config(write_rig(tmp_path_factory.mktemp("rig")))


def test_virtual_rig_is_a_rig_that_tracks_the_virtual_plate(config, tmp_path):
    with open_rig(config, session=tmp_path / "s") as rig:
        assert isinstance(rig, VirtualRig) and isinstance(rig, Rig)
        assert rig.n_notes == 52 and rig.plate_size_mm == (50.0, 50.0)
        start = np.array([[10.0, 10.0], [30.0, 40.0]])
        xy = rig.reset(start, np.random.default_rng(0))
        np.testing.assert_allclose(xy, start, atol=0.1)
        for note in (9, 30, 9, 44):
            xy, off = rig.play(note)
            assert not off.any()
            # The tracker reports what the virtual plate did, through the frames (0.1 mm: 0.8 px at this small
            # frame, where the realistic look's one-sided rings pull the centroid; a fifteenth of the tolerance).
            np.testing.assert_allclose(xy, rig.plate.xy_mm, atol=0.1)
        assert len(rig.latencies_ms) == 4 and all(v > 0 for v in rig.latencies_ms)


def test_same_seeds_same_episode_and_the_plate_has_its_own_noise(config, tmp_path):
    def episode(seed: int, session: str) -> np.ndarray:
        with open_rig(config, session=tmp_path / session) as rig:
            rig.reset(np.array([[25.0, 25.0]]), np.random.default_rng(seed))
            return np.array([rig.play(n)[0] for n in (5, 17, 33, 5)])

    a, b, c = episode(1, "a"), episode(1, "b"), episode(2, "c")
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_an_episode_does_not_depend_on_what_ran_before(config, tmp_path):
    """What a resumed training run relies on: an episode is decided by its seed, not by the rig's history."""
    def episodes(seeds: list[int], session: str) -> np.ndarray:
        with open_rig(config, session=tmp_path / session) as rig:
            for seed in seeds:
                rig.reset(np.array([[25.0, 25.0]]), np.random.default_rng(seed))
                xy = np.array([rig.play(n)[0] for n in (5, 17, 33)])
            return xy

    np.testing.assert_array_equal(episodes([4], "fresh"), episodes([8, 4], "after"))


def test_the_session_is_a_recording_written_play_by_play(config, tmp_path):
    folder = tmp_path / "session"
    rig = open_rig(config, session=folder)
    rig.reset(np.array([[10.0, 10.0]]), np.random.default_rng(0))
    rig.play(3)
    rig.play(4)
    # Each play is written when the next note is chosen: two plays made, one on disk so far.
    assert len(pd.read_csv(folder / "plays.csv")) == 1
    rig.play(5)
    assert len(pd.read_csv(folder / "plays.csv")) == 2
    rig.close()
    recording = open_recording(folder)
    assert recording.layout == "pairs" and len(recording.plays) == 3
    assert recording.plays["note"].tolist() == [3, 4, 5]
    np.testing.assert_allclose(recording.corners_px, rig.corners_px)
    plays = pd.read_csv(folder / "plays.csv")
    assert plays.columns.tolist() == ["play", "note", "frequency_hz", "amplitude", "duration_ms", "start_frame",
                                      "end_frame"]
    assert plays["start_frame"].tolist() == [0, 2, 4] and plays["end_frame"].tolist() == [1, 3, 5]
    with open(folder / "tracker.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == TRACKER_COLUMNS and len(rows) == 3
    # The out frame of a play and the in frame of the next are one file (a hard link).
    outs = sorted(folder.glob("*_000000_*_out.jpg"))
    ins = sorted(folder.glob("*_000001_*_in.jpg"))
    assert outs[0].stat().st_ino == ins[0].stat().st_ino
    assert float(rows[-1]["x_mm"]) == pytest.approx(rig.plate.xy_mm[0, 0], abs=0.1)


def test_a_crash_keeps_every_play_before_it(config, tmp_path, monkeypatch):
    folder = tmp_path / "session"
    calls = {"n": 0}
    original = VirtualOutput.play

    def failing(self, note_index):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError("amplifier fault")
        original(self, note_index)

    monkeypatch.setattr(VirtualOutput, "play", failing)
    with pytest.raises(OSError, match="amplifier fault"):
        with open_rig(config, session=folder) as rig:
            rig.reset(np.array([[20.0, 20.0]]), np.random.default_rng(0))
            for note in (1, 2, 3, 4, 5):
                rig.play(note)
    assert open_recording(folder).plays["note"].tolist() == [1, 2, 3]


def test_an_interrupted_write_is_repaired(config, tmp_path):
    folder = tmp_path / "session"
    with open_rig(config, session=folder) as rig:
        rig.reset(np.array([[20.0, 20.0]]), np.random.default_rng(0))
        rig.play(1)
    # A hard kill between the two renames of a play leaves an in image alone, and maybe a temporary file.
    alone = folder / "session_000001_1109_500_0.500_in.jpg"
    alone.write_bytes(b"x")
    (folder / ".session_000001_1109_500_0.500_out.jpg.1234.tmp").write_bytes(b"x")
    with pytest.raises(InputError, match="no matching _out image"):
        open_recording(folder)
    assert repair_session(folder) == 2
    assert len(open_recording(folder).plays) == 1


def test_a_session_without_plays_leaves_nothing_and_an_existing_folder_is_refused(config, tmp_path):
    with open_rig(config, session=tmp_path / "empty"):
        pass
    assert not (tmp_path / "empty").exists()
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "keep.txt").write_text("mine")
    with pytest.raises(InputError, match="exists; every rig session is written into a new folder"):
        open_rig(config, session=tmp_path / "taken")
    assert (tmp_path / "taken" / "keep.txt").read_text() == "mine"


def test_a_lost_particle_ends_the_episode_after_max_lost_frames(config, tmp_path):
    with open_rig(config, session=tmp_path / "s") as rig:
        env = PlateEnv(rig=rig, start=[(25.0, 25.0)], target=[(40.0, 10.0)])
        env.reset(seed=0)
        frames = rig.virtual_camera.frames
        rig.plate.on_plate[:] = False  # the ball falls through a crack: the camera no longer sees it
        _, reward, terminated, _, info = env.step(3)
        assert terminated and info["failure"] and not info["success"]
        assert rig.virtual_camera.frames - frames == config.safety.max_lost_frames
        np.testing.assert_allclose(info["positions_mm"], [[25.0, 25.0]], atol=0.1)  # its last position
        assert np.isfinite(reward)


def test_the_play_limit_of_the_safety_section(tmp_path):
    config = read_rig_config(write_rig(tmp_path, rig_doc(**{"safety.max_plays_per_episode": 2})))
    with open_rig(config, session=tmp_path / "s") as rig:
        rig.reset(np.array([[25.0, 25.0]]), np.random.default_rng(0))
        rig.play(1)
        rig.play(1)
        with pytest.raises(InputError, match="safety: 2 plays in this episode"):
            rig.play(1)
        rig.reset(np.array([[25.0, 25.0]]), np.random.default_rng(0))
        rig.play(1)  # a new episode may play again


def test_virtual_rig_refuses_what_does_not_fit(tmp_path):
    with pytest.raises(InputError, match="key 'signal.backend' must be null for a virtual camera"):
        open_rig(read_rig_config(write_rig(tmp_path, rig_doc(**{"signal.backend": "sounddevice",
                                                                 "signal.channel": 1}))))
    with pytest.raises(InputError, match=r"key 'plate_size_mm' is \[40.0, 40.0\], but the virtual plate is"):
        from chladni_models.plates.reference import reference_plate

        open_rig(read_rig_config(write_rig(tmp_path, rig_doc(plate_size_mm=[40, 40]))),
                 plate_model=reference_plate(0))


def camera_rig(config, tmp_path, **options) -> tuple[CameraRig, VirtualPlate]:
    """A :class:`CameraRig` (the real rig's class) over the virtual plate's camera and output."""
    from chladni_models.plates.reference import reference_plate
    from chladni_models.recordings.camera import SyntheticCamera

    plate = VirtualPlate(reference_plate(0), seed=1)
    synthetic = SyntheticCamera(plate_size_mm=(50.0, 50.0), frame_px=384, particle_diameter_mm=0.6,
                                look="realistic", seed=2)
    camera = VirtualCamera(plate, synthetic, 42.0)
    rig = CameraRig(config, camera, VirtualOutput(config.signal, config.notes, plate=plate), realtime=False,
                    session=tmp_path / "session", **options)
    return rig, plate


def test_reset_without_a_model_asks_the_operator_and_finds_the_particles(config, tmp_path):
    asked = []
    rig, plate = camera_rig(config, tmp_path, operator=lambda message: (asked.append(message),
                                                                         plate.place([[12.0, 11.0]])))
    plate.place([[30.0, 30.0]])  # where the ball was sprinkled
    with rig:
        xy = rig.reset(np.array([[12.0, 11.0]]), np.random.default_rng(0))
    assert asked == ["place particle 0 at (12.0, 11.0) mm"]
    np.testing.assert_allclose(xy, [[12.0, 11.0]], atol=0.1)


def test_reset_with_a_model_homes_the_particles_with_greedy(config, tmp_path):
    from chladni_models.plates.reference import reference_plate

    rig, plate = camera_rig(config, tmp_path, home_model=reference_plate(0),
                            operator=lambda message: pytest.fail(f"asked the operator: {message}"))
    plate.place([[20.0, 14.0]])
    with rig:
        xy = rig.reset(np.array([[10.0, 10.0]]), np.random.default_rng(0))
        # Homed to within 1.5 mm by the tracker; the position reported is a fresh frame's (up to 0.1 mm of
        # measurement noise at this small frame size).
        assert np.hypot(*(xy[0] - [10.0, 10.0])) <= 1.5 + 0.1
        np.testing.assert_allclose(xy, plate.xy_mm, atol=0.1)
        assert rig.plays > 0 and rig.plays_in_episode == 0  # homing plays do not count against the episode
        rig.play(3)
    phases = pd.read_csv(tmp_path / "session" / "tracker.csv")["phase"]
    assert set(phases[:-1]) == {"home"} and phases.iloc[-1] == "control"


def test_fit_video_refits_the_plate_from_a_session(tmp_path):
    """fit-video on a session: every ball of every play becomes a sample, and the samples are the truth plate's.

    The clean look: ``chladni track`` locates the realistic look's 5 px rings (512 px frames) by a learnt profile
    that finds one ball of three in these sparse frames (at 1024 px it finds all three; see the report)."""
    from chladni_models.core.fileio import read_parquet_table
    from chladni_models.plates.model import PlateModel
    from chladni_models.plates.reference import reference_plate
    from pipelines.cli import main

    config = read_rig_config(write_rig(tmp_path, rig_doc(**{"camera.frame_px": 512, "camera.look": "clean"})))
    truth = reference_plate(0)
    notes = (14, 40)
    with open_rig(config, session=tmp_path / "session", plate_model=truth) as rig:
        rng = np.random.default_rng(0)
        for _ in range(4):
            rig.reset(rng.uniform(12, 38, (3, 2)), rng)
            for k in range(30):
                xy, off = rig.play(notes[k % 2])
                if off.any():
                    break
        plays = rig.plays
    assert plays >= 100
    assert main(["fit-video", str(tmp_path / "session"), "--out", str(tmp_path / "refit.parquet"), "--jobs", "1",
                 "--samples-out", str(tmp_path / "samples.parquet"), "--min-samples", "40", "--grid", "11"]) == 0
    samples = pd.read_parquet(tmp_path / "samples.parquet")
    counts = read_parquet_table(tmp_path / "samples.parquet")[1]["counts"]
    assert counts["plays"] == plays and counts["plays_kept"] == plays
    assert len(samples) == 3 * plays and set(samples["note"]) == set(notes)
    # The samples follow the truth: displacement minus the truth's mean field is the truth's noise.
    xy = samples[["x_mm", "y_mm"]].to_numpy()
    k = samples["note"].to_numpy()
    residual = samples[["dx_mm", "dy_mm"]].to_numpy() - truth.displacement(k, xy)
    simulator = VirtualPlate(truth).simulator
    noise = simulator.noise_std(xy[:, None, :], k)[:, 0]
    ratio = np.sqrt(np.mean(residual**2) / np.mean(noise.astype(float) ** 2))
    assert 0.7 < ratio < 1.4, ratio
    refit = PlateModel.read(tmp_path / "refit.parquet")
    fitted = [n for n in range(52) if np.isfinite(refit.dx_mm[n]).any()]
    assert fitted and set(fitted) <= set(notes)


def test_training_on_the_virtual_rig_records_every_play(tmp_path):
    """The learner trains on ``PlateEnv(rig=open_rig(...))`` exactly as on the simulator (`chladni train --rig`)."""
    from chladni_models.core.task import Task
    from chladni_models.learning import config_from_dict
    from chladni_models.learning.loop import train

    config = read_rig_config(write_rig(tmp_path))
    with open_rig(config, session=tmp_path / "session") as rig:
        env = PlateEnv(rig=rig, start=[(10.0, 10.0)], target=[(16.0, 10.0)], start_mode="box")
        task = Task.from_env(env, [(16.0, 10.0)], 1.5, [(10.0, 10.0)])
        result = train(env, task, config_from_dict("nfq"), episodes=3, seed=0, max_plays=15, eval_every=0)
        plays = rig.plays
    assert result is not None and plays > 3
    assert len(pd.read_csv(tmp_path / "session" / "plays.csv")) == plays


def test_the_virtual_plate_s_balls_collide_instead_of_overlapping():
    from scipy.spatial.distance import pdist

    from chladni_models.plates.reference import reference_plate

    plate = VirtualPlate(reference_plate(0, grid=11, n_notes=4), seed=0, particle_diameter_mm=0.6)
    plate.place([[20.0, 20.0], [20.1, 20.0], [20.0, 20.05], [30.0, 30.0]])
    assert pdist(plate.xy_mm[:3]).min() >= 0.6 - 1e-3  # placed on top of each other: pushed to contact
    assert np.allclose(plate.xy_mm[3], [30.0, 30.0])  # a ball clear of the others stays where it was put
    # Balls sent to one place by the plays stay a diameter apart (the simulator alone would overlap them).
    plate.place(np.column_stack([np.linspace(24.0, 26.0, 12), np.full(12, 25.0)]))
    for note in [0, 1, 2, 3] * 5:
        plate.play(note)
        xy, _ = plate.visible()
        assert len(xy) < 2 or pdist(xy).min() >= 0.6 - 1e-3
    with pytest.raises(ValueError, match="particle_diameter_mm"):
        VirtualPlate(reference_plate(0, grid=11, n_notes=4), particle_diameter_mm=0)
