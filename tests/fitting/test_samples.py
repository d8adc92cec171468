"""Per-play displacement samples against the truth (video and image pairs), counts and bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import read_parquet_table, write_parquet_table
from chladni_models.fitting.samples import SAMPLE_COLUMNS, displacement_errors, extract_samples, samples_from_recording
from chladni_models.plates.model import PlateModel
from chladni_models.plates.reference import reference_plate
from chladni_models.recordings.folder import open_recording
from chladni_models.recordings.synthetic import TRUTH_FILE, SynthRecordingParameters, synth_recording
from chladni_models.tracking import track_recording
from pipelines.cli import main


@pytest.fixture(scope="module")
def truth_plate():
    return reference_plate(1, grid=26, n_notes=6)


@pytest.fixture(scope="module", params=["video", "pairs"])
def tracked(request, tmp_path_factory, truth_plate):
    layout = request.param
    folder = tmp_path_factory.mktemp("samples") / layout
    params = SynthRecordingParameters(n_particles=60 if layout == "video" else 80,
                                      plays_per_note=1 if layout == "video" else 2, size_px=1024, layout=layout,
                                      seed=5)
    synth_recording(truth_plate, folder, params, progress=False)
    tracks, _ = track_recording(folder, progress=False)
    return folder, tracks


def _truth_samples(folder):
    truth = pd.read_parquet(folder / TRUTH_FILE)
    rec = open_recording(folder)
    samples, _ = samples_from_recording(truth, rec, average_rest=False)
    return truth, samples


def test_truth_samples_are_the_true_motion(tracked):
    folder, _ = tracked
    truth, samples = _truth_samples(folder)
    plays = open_recording(folder).plays
    row = plays.iloc[3]
    s = truth[truth["frame"] == row["start_frame"]].set_index("particle")
    e = truth[truth["frame"] == row["end_frame"]].set_index("particle")
    common = s.index.intersection(e.index)
    got = samples[samples["play"] == row["play"]].set_index("particle").loc[common]
    np.testing.assert_allclose(got["dx_mm"], e.loc[common, "x_mm"] - s.loc[common, "x_mm"], atol=1e-12)
    np.testing.assert_allclose(got["dy_mm"], e.loc[common, "y_mm"] - s.loc[common, "y_mm"], atol=1e-12)
    assert (got["note"] == row["note"]).all()


def test_displacements_match_the_truth(tracked):
    folder, tracks = tracked
    _, true_samples = _truth_samples(folder)
    samples, meta = extract_samples(tracks, folder)
    assert len(samples) >= 0.99 * len(true_samples)
    err = displacement_errors(samples, true_samples, match_radius_mm=0.05)
    assert np.mean(err <= 0.01) >= 0.99  # mm
    assert meta["counts"]["kept"] == len(samples)


def test_samples_table_contract(tracked, truth_plate):
    folder, tracks = tracked
    samples, meta = extract_samples(tracks, folder)
    assert samples.columns.tolist() == SAMPLE_COLUMNS
    assert samples["note"].dtype == np.int64 and samples["play"].dtype == np.int64
    assert samples["note"].between(0, 51).all()
    assert meta["table"] == "samples"
    assert meta["plate"] == {"width_mm": 50.0, "height_mm": 50.0}
    assert len(meta["notes"]) == 52
    assert set(meta["notes"][0]) == {"note", "name", "frequency_hz", "amplitude", "duration_ms"}
    assert meta["notes"][0]["name"] == "C6"
    assert set(meta["counts"]) >= {"plays", "plays_damaged", "lost", "appeared", "kept"}
    # Same form as a plate model's note table.
    ref = PlateModel.metadata(truth_plate)["notes"][0]
    assert set(ref) == set(meta["notes"][0])


def _blank_recording(folder, n_frames=40):
    (folder / "frames").mkdir(parents=True)
    for k in range(n_frames):
        cv2.imwrite(str(folder / "frames" / f"{k:04d}.png"), np.full((256, 256), 80, np.uint8))
    pd.DataFrame({"play": [0, 1], "note": ["C6", "D6"], "start_frame": [2, 20],
                  "end_frame": [10, 30]}).to_csv(folder / "plays.csv", index=False)
    (folder / "recording.json").write_text(json.dumps({
        "fps": 42, "plate_size_mm": [50, 50], "corners_px": [[0, 0], [255, 0], [255, 255], [0, 255]],
        "particle_diameter_mm": 0.6}))
    return folder


def _tracks(frames, particles_per_frame, move=lambda f, p: (0.0, 0.0)):
    rows = []
    for f in frames:
        for p in particles_per_frame(f):
            dx, dy = move(f, p)
            x, y = 10.0 + 5 * p + dx, 20.0 + dy
            rows.append({"frame": f, "particle": p, "x_px": x * 2.5, "y_px": y * 2.5, "x_mm": x, "y_mm": y,
                         "mass": 100.0, "size": 2.0, "recording": "r"})
    return pd.DataFrame(rows)


def test_counts_lost_appeared_and_damaged_plays(tmp_path):
    folder = _blank_recording(tmp_path / "r")
    # Play 0 (frames 2-10): ball 2 leaves the plate, ball 3 is sprinkled after it; play 1 (20-30): frame 25
    # is missing (damaged), so the play is dropped.
    def present(f):
        ids = [0, 1] + ([2] if f <= 6 else []) + ([3] if f >= 10 else [])
        return ids

    tracks = _tracks([f for f in range(40) if f != 25], present,
                     move=lambda f, p: (0.3 if f >= 10 and p == 0 else 0.0, -0.2 if f >= 10 and p == 1 else 0.0))
    samples, meta = extract_samples(tracks, folder)
    c = meta["counts"]
    assert c["plays"] == 2 and c["plays_damaged"] == 1 and meta["damaged_plays"] == [1]
    assert c["lost"] == 1 and c["appeared"] == 1 and c["kept"] == 2
    assert samples["particle"].tolist() == [0, 1]
    np.testing.assert_allclose(samples["dx_mm"], [0.3, 0.0])
    np.testing.assert_allclose(samples["dy_mm"], [0.0, -0.2])
    np.testing.assert_allclose(samples["x_mm"], [10.0, 15.0])


def test_rest_averaging_ignores_a_bumped_frame(tmp_path):
    folder = _blank_recording(tmp_path / "r")
    # Ball 0 sits still before play 0 except for a bump of 3 px on frame 0 (more than rest_tolerance_px).
    tracks = _tracks(range(40), lambda f: [0], move=lambda f, p: (1.2 if f == 0 else 0.0, 0.0))
    samples, _ = extract_samples(tracks, folder)
    assert samples["x_mm"].iloc[0] == pytest.approx(10.0)


def test_bad_tracks(tmp_path, capsys):
    folder = _blank_recording(tmp_path / "r")
    tracks = _tracks(range(40), lambda f: [0, 1])
    bad = tracks.copy()
    bad.loc[5, "x_mm"] = np.nan
    with pytest.raises(InputError, match="NaN"):
        extract_samples(bad, folder)
    path = tmp_path / "tracks.parquet"
    write_parquet_table(tracks.drop(columns=["y_mm"]), path, {"table": "tracks"})
    out = tmp_path / "samples.parquet"
    assert main(["samples", str(path), "--recording", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lacks column(s) y_mm" in err[0]
    assert not out.exists()
    # NaN positions through the command: the message names the tracks file and the column.
    write_parquet_table(bad, path, {"table": "tracks"})
    assert main(["samples", str(path), "--recording", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"chladni samples: error: {path}:") and "x_mm" in err[0]
    assert not out.exists()
    (folder / "plays.csv").write_text("play,note,start_frame,end_frame\n0,Q9,2,10\n")
    write_parquet_table(tracks, path, {"table": "tracks"})
    assert main(["samples", str(path), "--recording", str(folder), "--out", str(out)]) == 2
    assert "unknown note 'Q9'" in capsys.readouterr().err
    assert not out.exists()


def test_end_to_end_cli(tmp_path, capsys):
    ref = tmp_path / "ref.parquet"
    rec = tmp_path / "raw_videos" / "demo"
    assert main(["synth-plate", "--seed", "2", "--grid", "11", "--notes", "4", "--out", str(ref)]) == 0
    assert main(["synth-recording", "--truth", str(ref), "--out", str(rec), "--particles", "30",
                 "--plays-per-note", "1", "--size", "384", "--seed", "7"]) == 0
    assert (rec / "video.mp4").exists() and (rec / "plays.csv").exists() and (rec / TRUTH_FILE).exists()
    assert main(["track", str(rec), "--out", str(tmp_path / "tracks.parquet")]) == 0
    assert main(["samples", str(tmp_path / "tracks.parquet"), "--recording", str(rec), "--out",
                 str(tmp_path / "samples.parquet")]) == 0
    samples, meta = read_parquet_table(tmp_path / "samples.parquet", required=SAMPLE_COLUMNS)
    assert meta["table"] == "samples" and meta["provenance"]["producer"] == "chladni samples"
    assert meta["provenance"]["upstream"][0]["producer"] == "chladni track"
    assert sorted(samples["note"].unique()) == [0, 1, 2, 3]
    assert len(samples) >= 4 * 30 * 0.95
    out = capsys.readouterr().out
    assert "samples from 4 of 4 plays" in out
    # Same command and seed: same recording.
    rec2 = tmp_path / "raw_videos" / "demo2"
    assert main(["synth-recording", "--truth", str(ref), "--out", str(rec2), "--particles", "30",
                 "--plays-per-note", "1", "--size", "384", "--seed", "7"]) == 0
    a = pd.read_parquet(rec / TRUTH_FILE).drop(columns="recording")
    b = pd.read_parquet(rec2 / TRUTH_FILE).drop(columns="recording")
    pd.testing.assert_frame_equal(a, b)
    assert (rec / "plays.csv").read_text() == (rec2 / "plays.csv").read_text()
    assert main(["synth-recording", "--truth", str(ref), "--out", str(rec2)]) == 2


@pytest.mark.slow
def test_default_recording_end_to_end(tmp_path):
    """The default synthetic recording (what `make demo` uses): enough, accurate samples for every note."""
    truth = reference_plate(0)
    folder = tmp_path / "default"
    synth_recording(truth, folder, progress=False)
    tracks, _ = track_recording(folder, jobs=2, progress=False)
    samples, _meta = extract_samples(tracks, folder)
    per_note = samples.groupby("note").size()
    assert len(per_note) == 52 and per_note.min() >= 3000
    _, true_samples = _truth_samples(folder)
    assert len(samples) >= 0.99 * len(true_samples)
    err = displacement_errors(samples, true_samples, match_radius_mm=0.05)
    # 512 px frames (8.8 px/mm): a 0.02 mm bound is 0.18 px.
    assert np.mean(err <= 0.02) >= 0.99


def test_balls_pushed_off_the_plate_are_gone(tmp_path):
    """A plate that pushes every ball 8 mm to the right: those within 8 mm of the edge fall off."""
    from chladni_models.core.notes import chromatic_notes

    grid = np.array([0.0, 50.0])
    shape = (1, 2, 2)
    plate = PlateModel(grid, grid, np.full(shape, 8.0), np.zeros(shape), np.full(shape, 0.01),
                       np.full(shape, 0.01), notes=chromatic_notes(1))
    folder = tmp_path / "push"
    summary = synth_recording(plate, folder, SynthRecordingParameters(n_particles=50, plays_per_note=3,
                                                                      size_px=256, seed=8, reset_every=0),
                              progress=False)
    assert summary["n_fallen"] > 0
    truth = pd.read_parquet(folder / TRUTH_FILE)
    assert truth["x_mm"].between(0, 50).all()
    samples, meta = extract_samples(truth, folder)
    # The balls that fell were seen before their last play but not after it; every other ball moved 8 mm.
    assert meta["counts"]["lost"] == summary["n_fallen"]
    np.testing.assert_allclose(samples["dx_mm"], 8.0, atol=0.1)
    assert (samples["x_mm"] <= 42.1).all()


def _plays_recording(folder, n_plays, frames_per_play=6):
    """A blank image recording with ``n_plays`` plays of distinct notes, back to back."""
    n_frames = n_plays * frames_per_play + 2
    (folder / "frames").mkdir(parents=True)
    for k in range(n_frames):
        cv2.imwrite(str(folder / "frames" / f"{k:04d}.png"), np.full((256, 256), 80, np.uint8))
    starts = 1 + frames_per_play * np.arange(n_plays)
    pd.DataFrame({"play": np.arange(n_plays), "note": np.arange(n_plays), "start_frame": starts,
                  "end_frame": starts + frames_per_play - 2}).to_csv(folder / "plays.csv", index=False)
    (folder / "recording.json").write_text(json.dumps({
        "fps": 42, "plate_size_mm": [50, 50], "corners_px": [[0, 0], [255, 0], [255, 255], [0, 255]],
        "particle_diameter_mm": 0.6}))
    return folder, n_frames


def test_a_track_that_never_moves_is_dropped_and_counted(tmp_path, caplog):
    folder, n_frames = _plays_recording(tmp_path / "r", n_plays=8)
    rec = open_recording(folder)
    plays = rec.plays
    # Particle 0 is moved 0.3 mm by every play; particle 1 (a dust speck) sits still through all 8 notes;
    # particle 2 moves in only one play and is kept.
    def shift(f, p):
        done = int((plays["end_frame"] <= f).sum())
        return {0: (0.3 * done, 0.0), 1: (0.0, 0.0), 2: (0.5 if done >= 4 else 0.0, 0.0)}[p]

    tracks = _tracks(range(n_frames), lambda f: [0, 1, 2], move=shift)
    tracks["recording"] = rec.name
    with caplog.at_level("WARNING"):
        samples, meta = samples_from_recording(tracks, rec)
    assert set(samples["particle"]) == {0, 2}
    assert meta["counts"]["stuck_particles"] == 1 and meta["counts"]["stuck_samples"] == 8
    assert meta["stillness"]["stuck_particles"] == [1]
    assert "never moved" in caplog.text
    kept, meta = samples_from_recording(tracks, rec, still_plays=0)
    assert set(kept["particle"]) == {0, 1, 2} and meta["counts"]["stuck_particles"] == 0
    # Fewer plays than still_plays: a still track is not judged.
    few, meta = samples_from_recording(tracks, rec, still_plays=9)
    assert 1 in set(few["particle"]) and meta["counts"]["stuck_particles"] == 0
