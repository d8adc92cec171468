"""Tracking against the truth of small synthetic recordings (video and image pairs), and bad input."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from chladni_models.core.errors import InputError
from chladni_models.core.fileio import read_parquet_table
from chladni_models.plates.reference import reference_plate
from chladni_models.recordings.synthetic import TRUTH_FILE, SynthRecordingParameters, synth_recording
from chladni_models.tracking import TRACK_COLUMNS, track_recording
from pipelines.cli import main


@pytest.fixture(scope="module")
def truth_plate():
    return reference_plate(0, grid=26, n_notes=6)


def _make(tmp_path_factory, truth, name, **kw):
    folder = tmp_path_factory.mktemp("rec") / name
    params = SynthRecordingParameters(**{"n_particles": 40, "plays_per_note": 1, "size_px": 1024, "seed": 1, **kw})
    summary = synth_recording(truth, folder, params, progress=False)
    return folder, summary


@pytest.fixture(scope="module")
def video(tmp_path_factory, truth_plate):
    folder, summary = _make(tmp_path_factory, truth_plate, "video")
    tracks, meta = track_recording(folder, progress=False)
    return folder, summary, tracks, meta


@pytest.fixture(scope="module")
def pairs(tmp_path_factory, truth_plate):
    folder, summary = _make(tmp_path_factory, truth_plate, "pairs", layout="pairs", n_particles=80)
    tracks, meta = track_recording(folder, progress=False)
    return folder, summary, tracks, meta


def _score(tracks: pd.DataFrame, truth: pd.DataFrame, match_px: float):
    n_true = n_found = n_match = 0
    errors = []
    by_frame = dict(tuple(tracks.groupby("frame")))
    for frame, t in truth.groupby("frame"):
        f = by_frame.get(frame)
        n_true += len(t)
        if f is None:
            continue
        n_found += len(f)
        d, i = cKDTree(f[["x_px", "y_px"]].to_numpy()).query(t[["x_px", "y_px"]].to_numpy())
        ok = d < match_px
        n_match += len(np.unique(i[ok]))
        if not t["moving"].iloc[0]:
            errors.append(f[["x_px", "y_px"]].to_numpy()[i[ok]] - t[["x_px", "y_px"]].to_numpy()[ok])
    e = np.vstack(errors)
    return n_match / n_true, (n_found - n_match) / n_found, float(np.sqrt((e**2).sum(1).mean()))


@pytest.mark.parametrize("layout", ["video", "pairs"])
def test_detection_against_truth(layout, video, pairs):
    folder, _, tracks, meta = video if layout == "video" else pairs
    truth = pd.read_parquet(folder / TRUTH_FILE)
    diameter_px = meta["detection"]["diameter_px"]
    recall, false_pos, rms = _score(tracks, truth, diameter_px / 2)
    assert recall >= 0.995
    assert false_pos <= 0.005
    assert rms <= 0.1  # px, 2-D, at rest


def test_tracks_table_contract(video):
    folder, summary, tracks, meta = video
    assert tracks.columns.tolist() == TRACK_COLUMNS
    assert tracks["frame"].dtype == np.int64 and tracks["particle"].dtype == np.int64
    assert set(tracks["recording"]) == {folder.name}
    assert meta["table"] == "tracks"
    assert meta["plate"] == {"width_mm": 50.0, "height_mm": 50.0}
    assert meta["recording"]["fps"] == 42.0 and meta["recording"]["camera"]
    assert meta["damaged_frames"] == [] and "provenance" in meta
    assert tracks["frame"].max() == summary["n_frames"] - 1
    # No particle appears twice in a frame.
    assert not tracks.duplicated(["frame", "particle"]).any()


def test_mm_positions_follow_the_homography(video):
    folder, _, tracks, _ = video
    truth = pd.read_parquet(folder / TRUTH_FILE)
    t = truth[truth["frame"] == 0]
    f = tracks[tracks["frame"] == 0]
    d, _i = cKDTree(f[["x_mm", "y_mm"]].to_numpy()).query(t[["x_mm", "y_mm"]].to_numpy())
    assert np.all(d < 0.01)  # mm: 0.6 mm balls, ~20 px per mm


def test_video_tracks_link_through_plays(video):
    folder, _, tracks, _ = video
    plays = pd.read_csv(folder / "plays.csv")
    truth = pd.read_parquet(folder / TRUTH_FILE)
    # The balls present at a play's start keep their particle id to its end, as in the truth.
    for _, play in plays.iterrows():
        s, e = play["start_frame"], play["end_frame"]
        ts = truth[truth["frame"] == s].set_index("particle")
        te = truth[truth["frame"] == e].set_index("particle")
        common = ts.index.intersection(te.index)
        fs = tracks[tracks["frame"] == s]
        fe = tracks[tracks["frame"] == e]
        _, i_s = cKDTree(fs[["x_px", "y_px"]].to_numpy()).query(ts.loc[common, ["x_px", "y_px"]].to_numpy())
        _, i_e = cKDTree(fe[["x_px", "y_px"]].to_numpy()).query(te.loc[common, ["x_px", "y_px"]].to_numpy())
        same = fs["particle"].to_numpy()[i_s] == fe["particle"].to_numpy()[i_e]
        assert same.mean() >= 0.99


def test_parallel_jobs_give_the_same_tracks(video):
    folder, _, tracks, _ = video
    tracks2, _ = track_recording(folder, jobs=2, progress=False)
    pd.testing.assert_frame_equal(tracks, tracks2)


def test_damaged_frame_is_reported_and_skipped(tmp_path, truth_plate):
    folder = tmp_path / "images"
    synth_recording(truth_plate, folder, SynthRecordingParameters(n_particles=30, plays_per_note=1, size_px=512,
                                                                  layout="images", seed=2), progress=False)
    frames = sorted((folder / "frames").iterdir())
    plays = pd.read_csv(folder / "plays.csv")
    bad = int(plays["start_frame"].iloc[2]) + 5  # inside the third play
    frames[bad].write_bytes(frames[bad].read_bytes()[:200])  # a truncated JPEG
    tracks, meta = track_recording(folder, progress=False)
    assert meta["damaged_frames"] == [bad]
    assert bad not in set(tracks["frame"])
    assert tracks["frame"].nunique() == len(frames) - 1


def test_truncated_video_is_an_error(tmp_path, truth_plate, capsys):
    folder = tmp_path / "video"
    synth_recording(truth_plate, folder, SynthRecordingParameters(n_particles=20, plays_per_note=1, size_px=256,
                                                                  seed=3), progress=False)
    data = (folder / "video.mp4").read_bytes()
    (folder / "video.mp4").write_bytes(data[: len(data) // 2])
    out = tmp_path / "tracks.parquet"
    code = main(["track", str(folder), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "video" in err[0] and ("truncated" in err[0] or "unreadable" in err[0]
                                                    or "past the end" in err[0])
    assert not out.exists()


def test_recording_without_particles_is_an_error(tmp_path, truth_plate):
    folder = tmp_path / "empty"
    synth_recording(truth_plate, folder, SynthRecordingParameters(n_particles=10, plays_per_note=1, size_px=256,
                                                                  layout="images", seed=4), progress=False)
    import cv2

    for f in (folder / "frames").iterdir():
        cv2.imwrite(str(f), np.full((256, 256), 90, np.uint8))
    with pytest.raises(InputError, match="no particles found"):
        track_recording(folder, progress=False)


def test_track_cli_writes_the_table(tmp_path, video, capsys):
    folder = video[0]
    out = tmp_path / "tracks.parquet"
    assert main(["track", str(folder), "--out", str(out)]) == 0
    frame, meta = read_parquet_table(out, required=TRACK_COLUMNS, what="tracks table")
    pd.testing.assert_frame_equal(frame, video[2])
    assert meta["table"] == "tracks" and meta["provenance"]["producer"] == "chladni track"
    assert "tracks" in capsys.readouterr().out


def test_pairs_without_corners_need_them_on_the_command_line(tmp_path, pairs, capsys):
    folder = tmp_path / "pairs"
    shutil.copytree(pairs[0], folder)
    info = (folder / "recording.json").read_text()
    (folder / "recording.json").unlink()
    out = tmp_path / "tracks.parquet"
    assert main(["track", str(folder), "--out", str(out)]) == 2
    assert "corners" in capsys.readouterr().err
    import json

    c = json.loads(info)["corners_px"]
    flat = ",".join(str(v) for k in ("top_left", "top_right", "bottom_right", "bottom_left") for v in c[k])
    assert main(["track", str(folder), "--out", str(out), "--corners-px", flat]) == 0
    frame, _ = read_parquet_table(out)
    np.testing.assert_allclose(frame["x_mm"].to_numpy(), pairs[2]["x_mm"].to_numpy())


def test_truncated_avi_names_the_missing_frames(tmp_path, truth_plate, capsys):
    import json

    import cv2

    folder = tmp_path / "avi"
    synth_recording(truth_plate, folder, SynthRecordingParameters(n_particles=20, plays_per_note=1, size_px=256,
                                                                  layout="images", seed=6), progress=False)
    writer = cv2.VideoWriter(str(folder / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 42.0, (256, 256),
                             isColor=False)
    for f in sorted((folder / "frames").iterdir()):
        writer.write(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
    writer.release()
    shutil.rmtree(folder / "frames")
    info = json.loads((folder / "recording.json").read_text())
    info["frames"] = "video.avi"
    (folder / "recording.json").write_text(json.dumps(info))
    data = (folder / "video.avi").read_bytes()
    (folder / "video.avi").write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "tracks.parquet"
    assert main(["track", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "video.avi: truncated video" in err[0] and "do not decode" in err[0]
    assert not out.exists()
