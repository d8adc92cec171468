"""Recording layout: geometry, plays.csv and recording.json validation, the lab's image pairs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from chladni_models.core.errors import InputError
from chladni_models.core.notes import chromatic_notes
from chladni_models.recordings.folder import open_recording, pair_filename, read_plays
from chladni_models.recordings.homography import corner_list, homography, mm_to_px, px_to_mm
from pipelines.cli import main

CORNERS = [[20.0, 24.0], [230.0, 18.0], [236.0, 232.0], [16.0, 228.0]]


def _video_recording(folder: Path, n_frames: int = 30, size: int = 256, plays: pd.DataFrame | None = None,
                     info: dict | None = None) -> Path:
    """A tiny valid video recording: a grey plate with a few bright dots."""
    folder.mkdir(parents=True)
    writer = cv2.VideoWriter(str(folder / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 42.0, (size, size),
                             isColor=False)
    rng = np.random.default_rng(0)
    for _ in range(n_frames):
        image = np.full((size, size), 80, np.uint8)
        for x, y in rng.uniform(60, 200, (5, 2)):
            cv2.circle(image, (int(x), int(y)), 3, 230, -1)
        writer.write(image)
    writer.release()
    if plays is None:
        plays = pd.DataFrame({"play": [0, 1], "note": ["C6", 5], "frequency_hz": [1046.502, 1396.913],
                              "amplitude": [0.5, 0.4], "duration_ms": [500, 500], "start_frame": [2, 14],
                              "end_frame": [12, 26]})
    plays.to_csv(folder / "plays.csv", index=False)
    base = {"format_version": 1, "fps": 42.0, "plate_size_mm": [50, 50], "corners_px": CORNERS,
            "particle_diameter_mm": 0.6, "camera": "test", "material": "test"}
    base.update(info or {})
    (folder / "recording.json").write_text(json.dumps({k: v for k, v in base.items() if v is not None}))
    return folder


def test_homography_maps_corners_and_round_trips():
    h = homography(np.array(CORNERS), (50.0, 40.0))
    corners_mm = px_to_mm(h, np.array(CORNERS))
    np.testing.assert_allclose(corners_mm, [[0, 0], [50, 0], [50, 40], [0, 40]], atol=1e-9)
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 50, (100, 2))
    np.testing.assert_allclose(px_to_mm(h, mm_to_px(h, pts)), pts, atol=1e-9)
    # A tilted camera: the centre of the plate is where the diagonals cross, not the mean of the corners.
    c = np.array(CORNERS)
    a, b = c[0], c[2]
    u, v = c[1], c[3]
    t = np.linalg.solve(np.column_stack([b - a, u - v]), u - a)[0]
    np.testing.assert_allclose(px_to_mm(h, a + t * (b - a)), [25.0, 20.0], atol=1e-9)


def test_corner_forms():
    as_dict = {"top_left": CORNERS[0], "top_right": CORNERS[1], "bottom_right": CORNERS[2],
               "bottom_left": CORNERS[3]}
    flat = [v for pt in CORNERS for v in pt]
    np.testing.assert_array_equal(corner_list(as_dict), corner_list(CORNERS))
    np.testing.assert_array_equal(corner_list(flat), np.array(CORNERS))
    with pytest.raises(InputError, match="convex"):
        corner_list([CORNERS[0], CORNERS[2], CORNERS[1], CORNERS[3]])
    with pytest.raises(InputError, match="four"):
        corner_list(CORNERS[:3])


def _plays(**changes) -> pd.DataFrame:
    plays = pd.DataFrame({"play": [0, 1, 2], "note": ["C6", "A7", "3"],
                          "frequency_hz": [1046.502, 3520.0, 1244.508], "amplitude": [1, 1, 1],
                          "duration_ms": [500, 500, 500], "start_frame": [0, 30, 60], "end_frame": [22, 52, 82]})
    for key, value in changes.items():
        plays[key] = value
    return plays


def test_read_plays_resolves_notes(tmp_path):
    path = tmp_path / "plays.csv"
    _plays().to_csv(path, index=False)
    plays = read_plays(path, chromatic_notes(), n_frames=100)
    assert plays["note"].tolist() == [0, 21, 3]
    assert plays.columns.tolist() == ["play", "note", "frequency_hz", "amplitude", "duration_ms", "start_frame",
                                      "end_frame"]


@pytest.mark.parametrize(("changes", "n_frames", "message"), [
    ({"end_frame": [22, 52, 120]}, 100, "past the end"),
    ({"start_frame": [0, 20, 60]}, 100, "overlap"),
    ({"note": ["C6", "H7", "3"]}, 100, "unknown note 'H7'"),
    ({"note": ["C6", "A7", "99"]}, 100, "unknown note '99'"),
    ({"frequency_hz": [1046.502, 3000.0, 1244.508]}, 100, "does not match note A7"),
    ({"end_frame": [0, 52, 82]}, 100, "end_frame must be after"),
    ({"start_frame": [0.0, np.nan, 60.0]}, 100, "whole numbers"),
    ({"play": [0, 0, 2]}, 100, "duplicate play"),
])
def test_read_plays_rejects_bad_tables(tmp_path, changes, n_frames, message):
    path = tmp_path / "plays.csv"
    _plays(**changes).to_csv(path, index=False)
    with pytest.raises(InputError, match=message) as info:
        read_plays(path, chromatic_notes(), n_frames=n_frames)
    assert str(path) in str(info.value)


def test_read_plays_missing_columns(tmp_path):
    path = tmp_path / "plays.csv"
    _plays().drop(columns=["end_frame"]).to_csv(path, index=False)
    with pytest.raises(InputError, match="lacks column"):
        read_plays(path, chromatic_notes())


def test_open_video_recording(tmp_path):
    rec = open_recording(_video_recording(tmp_path / "rec"))
    assert rec.layout == "video"
    assert rec.frames.n_frames == 30
    assert rec.frames.shape == (256, 256)
    assert rec.plays["note"].tolist() == [0, 5]
    assert rec.px_per_mm == pytest.approx(4.3, abs=0.1)
    meta = rec.metadata()
    assert meta["fps"] == 42.0 and meta["n_frames"] == 30 and len(meta["corners_px"]) == 4


def test_recording_json_notes_get_defaults_and_the_canonical_form(tmp_path):
    plays = pd.DataFrame({"play": [0], "note": ["lo"], "start_frame": [2], "end_frame": [12]})
    notes = [{"name": "lo", "frequency_hz": 1000.0}, {"name": "hi", "frequency_hz": 2000.0, "duration_ms": 250}]
    rec = open_recording(_video_recording(tmp_path / "rec", plays=plays, info={"notes": notes}))
    assert list(rec.notes.columns) == ["note", "name", "frequency_hz", "amplitude", "duration_ms"]
    assert rec.notes["note"].tolist() == [0, 1] and rec.notes["amplitude"].isna().all()
    assert rec.notes["duration_ms"].tolist() == [500.0, 250.0]
    assert rec.plays[["note", "frequency_hz", "duration_ms"]].iloc[0].tolist() == [0, 1000.0, 500.0]


@pytest.mark.parametrize(("notes", "message"), [
    ([{"name": "lo"}], "'notes' must be a list"),
    ([], "'notes' must be a list"),
    ([{"name": "a", "frequency_hz": 1000}, {"name": "a", "frequency_hz": 2000}], "unique"),
    ([{"name": "a", "frequency_hz": "loud"}], "not a number"),
])
def test_bad_recording_json_notes(tmp_path, notes, message):
    folder = _video_recording(tmp_path / "rec", info={"notes": notes})
    with pytest.raises(InputError, match=message) as exc:
        open_recording(folder)
    assert str(exc.value).startswith(str(folder / "recording.json"))


@pytest.mark.parametrize(("info", "message"), [
    ({"fps": None}, "lacks 'fps'"),
    ({"corners_px": None}, "lacks 'corners_px'"),
    ({"corners_px": [[-40, 0], [230, 18], [236, 232], [16, 228]]}, "outside"),
    ({"corners_px": [[20, 24], [400, 18], [236, 232], [16, 228]]}, "outside"),
    ({"plate_size_mm": None}, "lacks 'plate_size_mm'"),
    ({"plate_size_mm": [50, -1]}, "plate_size_mm"),
    ({"format_version": 7}, "format_version"),
    ({"particle_diameter_mm": 0.01}, "at least 2 px"),
])
def test_inconsistent_recording_json(tmp_path, info, message):
    folder = _video_recording(tmp_path / "rec", info=info)
    with pytest.raises(InputError, match=message) as exc:
        open_recording(folder)
    assert "recording.json" in str(exc.value)


def test_missing_and_corrupt_files(tmp_path):
    folder = _video_recording(tmp_path / "rec")
    (folder / "recording.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        open_recording(folder)
    (folder / "recording.json").unlink()
    with pytest.raises(InputError, match="recording.json: no such file"):
        open_recording(folder)
    folder = _video_recording(tmp_path / "rec2")
    (folder / "video.avi").write_bytes(b"this is not a video" * 100)
    with pytest.raises(InputError, match="unreadable video"):
        open_recording(folder)
    folder = _video_recording(tmp_path / "rec3")
    (folder / "plays.csv").unlink()
    with pytest.raises(InputError, match="plays.csv: no such file"):
        open_recording(folder)
    with pytest.raises(InputError, match="no such recording folder"):
        open_recording(tmp_path / "absent")


def test_plays_past_the_end_of_the_video(tmp_path):
    plays = pd.DataFrame({"play": [0], "note": ["C6"], "start_frame": [2], "end_frame": [40]})
    folder = _video_recording(tmp_path / "rec", plays=plays)
    with pytest.raises(InputError, match="past the end of the recording \\(30 frames\\)"):
        open_recording(folder)


def _pairs(folder: Path, freqs=(1047, 1760), size: int = 256) -> Path:
    folder.mkdir(parents=True)
    image = np.full((size, size), 90, np.uint8)
    for i, f in enumerate(freqs):
        for side in ("in", "out"):
            cv2.imwrite(str(folder / pair_filename("lab", i, f, 500, 0.25, side)), image)
    return folder


def test_pairs_layout(tmp_path):
    folder = _pairs(tmp_path / "pairs")
    assert (folder / "lab_000001_1760_500_0.250_out.jpg").exists()
    with pytest.raises(InputError, match="corners"):
        open_recording(folder)
    rec = open_recording(folder, corners_px=[[5, 5], [250, 5], [250, 250], [5, 250]])
    assert rec.layout == "pairs"
    assert rec.plays["note"].tolist() == [0, 9]  # C6, A6
    assert rec.plays["start_frame"].tolist() == [0, 2] and rec.plays["end_frame"].tolist() == [1, 3]
    assert rec.frames.n_frames == 4
    (folder / "recording.json").write_text(json.dumps({"corners_px": [[5, 5], [250, 5], [250, 250], [5, 250]],
                                                        "plate_size_mm": 40}))
    rec = open_recording(folder)
    assert rec.plate_size_mm == (40.0, 40.0)


def test_pairs_with_bad_names(tmp_path):
    folder = _pairs(tmp_path / "pairs", freqs=(1047, 1500))
    corners = [[5, 5], [250, 5], [250, 250], [5, 250]]
    with pytest.raises(InputError, match="1500 Hz is not one of the recording's notes"):
        open_recording(folder, corners_px=corners)
    folder = _pairs(tmp_path / "pairs2")
    next(folder.glob("*_000001_*_out.jpg")).unlink()
    with pytest.raises(InputError, match="no matching _out image"):
        open_recording(folder, corners_px=corners)


def test_cli_bad_recording_exits_2_without_output(tmp_path, capsys):
    folder = _video_recording(tmp_path / "rec", info={"corners_px": [[0, 0], [500, 0], [500, 500], [0, 500]]})
    out = tmp_path / "tracks.parquet"
    assert main(["track", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "outside" in err[0] and "recording.json" in err[0]
    assert not out.exists()
    assert not list(tmp_path.glob("*.tmp"))


def test_damaged_frame_inside_a_video_is_reported_and_the_rest_stays_in_step(tmp_path):
    # An MJPG AVI whose 11th frame has its JPEG data wiped (the container's chunk headers intact): the source
    # must report exactly that frame as undecodable and keep the numbering of the others.
    import cv2

    from chladni_models.recordings.frames import FrameSource

    path = tmp_path / "video.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 40, (64, 64), False)
    for i in range(20):
        writer.write(np.full((64, 64), 10 * i, np.uint8))
    writer.release()
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
    assert len(starts) == 20
    end = starts[11] - 8  # the next frame's 8-byte AVI chunk header ("00dc" + size) stays
    assert bytes(data[end:end + 4]) == b"00dc"
    data[starts[10]:end] = bytes(end - starts[10])
    path.write_bytes(bytes(data))
    frames = dict(FrameSource("video", path).iter_frames())
    assert frames[10] is None
    good = {k: round(float(f.mean())) for k, f in frames.items() if f is not None}
    assert set(good) == set(range(20)) - {10}
    assert all(abs(v - 10 * k) <= 2 for k, v in good.items())
