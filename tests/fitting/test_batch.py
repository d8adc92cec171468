"""Batches of recordings on the sweep's engine: `chladni track` and `chladni fit-video` over several recordings or a
folder of them (one Dask task per recording) give what they give one recording at a time; fit-video pools the
samples of one plate's recordings into one model with every recording in its provenance and says per recording
how far it departs from the pool; bad batches are one line."""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pyarrow.parquet as pq
import pytest

from chladni_models.plates.model import PlateModel
from chladni_models.plates.reference import reference_plate
from pipelines.cli import main


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Two small synthetic video recordings of one reference plate (seeds 1 and 2) in one folder.

    The clean look: 320 px puts 5.4 px on a mm, where the realistic look's rings are 3 px across, below the
    lab's camera (10-16 px/mm) and what the ring tracker is made for (measured: 9-11 % spurious samples and
    a median error of 17-19 um there, against 0-1 % and 8 um on the clean look); the pooling is the subject here.
    """
    folder = tmp_path_factory.mktemp("batch")
    reference_plate(1, grid=26, n_notes=2).write(folder / "truth.parquet")
    for seed in (1, 2):
        assert main(["synth-recording", "--truth", str(folder / "truth.parquet"), "--out",
                     str(folder / "recs" / f"r{seed}"), "--particles", "80", "--plays-per-note", "3", "--size",
                     "320", "--seed", str(seed), "--look", "clean"]) == 0
    return folder


def test_track_of_a_folder_is_track_of_each_recording(recordings, tmp_path, capsys):
    recs = recordings / "recs"
    assert main(["track", str(recs), "--out", str(tmp_path / "batch.parquet"), "--jobs", "2"]) == 0
    out = capsys.readouterr().out
    assert "r1: " in out and "r2: " in out and "frames" in out
    batch = pd.read_parquet(tmp_path / "batch.parquet")
    one_by_one = []
    for name in ("r1", "r2"):
        assert main(["track", str(recs / name), "--out", str(tmp_path / f"{name}.parquet"), "--jobs", "1"]) == 0
        one_by_one.append(pd.read_parquet(tmp_path / f"{name}.parquet"))
    pd.testing.assert_frame_equal(batch, pd.concat(one_by_one, ignore_index=True), check_exact=True)
    meta = json.loads(pq.read_schema(tmp_path / "batch.parquet").metadata[b"chladni_models"])
    assert meta["provenance"]["parameters"]["recordings"] == [str(recs / "r1"), str(recs / "r2")]
    assert [r["recording"]["name"] for r in meta["recordings"]] == ["r1", "r2"]


def test_fit_video_pools_the_recordings_of_one_plate(recordings, tmp_path, capsys):
    recs = recordings / "recs"
    out = tmp_path / "pooled.parquet"
    samples_out = tmp_path / "samples.parquet"
    assert main(["fit-video", str(recs / "r1"), str(recs / "r2"), "--out", str(out), "--samples-out",
                 str(samples_out), "--grid", "26", "--jobs", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "Fitted 2 of " in lines[1]
    departures = [line for line in lines if "x the model's noise" in line]
    assert [line.split(":")[0].strip() for line in departures] == ["r1", "r2"]
    model = PlateModel.read(out)
    params = model.provenance["parameters"]
    assert params["recordings"] == [str(recs / "r1"), str(recs / "r2")]
    assert len(model.provenance["upstream"]) == 2
    ratios = [d["residual_ratio"] for d in params["departures"]]
    assert abs(ratios[0] - ratios[1]) < 0.1, ratios     # both are of the plate the pool describes
    samples = pd.read_parquet(samples_out)
    assert list(pd.unique(samples["recording"])) == ["r1", "r2"]
    # The pooled samples are those of each recording fitted alone (same tracker, same samples).
    assert main(["fit-video", str(recs / "r1"), "--out", str(tmp_path / "r1.parquet"), "--samples-out",
                 str(tmp_path / "r1_samples.parquet"), "--grid", "26", "--jobs", "1"]) == 0
    capsys.readouterr()
    alone = pd.read_parquet(tmp_path / "r1_samples.parquet")
    pd.testing.assert_frame_equal(samples[samples["recording"] == "r1"].reset_index(drop=True), alone,
                                  check_exact=True)
    assert model.n_samples.sum() > PlateModel.read(tmp_path / "r1.parquet").n_samples.sum()


def test_a_recording_of_another_plate_departs_from_the_pool(recordings, tmp_path, capsys):
    reference_plate(2, grid=26, n_notes=2).write(tmp_path / "other.parquet")
    odd = tmp_path / "odd"
    assert main(["synth-recording", "--truth", str(tmp_path / "other.parquet"), "--out", str(odd), "--particles",
                 "80", "--plays-per-note", "3", "--size", "320", "--seed", "3", "--look",
                 "clean"]) == 0  # the look of the pool (see the fixture)
    recs = recordings / "recs"
    assert main(["fit-video", str(recs), str(odd), "--out", str(tmp_path / "pooled.parquet"), "--grid", "26",
                 "--jobs", "2"]) == 0
    capsys.readouterr()
    away = {d["recording"]: d for d in PlateModel.read(tmp_path / "pooled.parquet").provenance["parameters"]
            ["departures"]}
    assert away["odd"]["residual_ratio"] > 1.2 * max(away["r1"]["residual_ratio"], away["r2"]["residual_ratio"]), away
    assert away["odd"]["bias_mm"] > max(away["r1"]["bias_mm"], away["r2"]["bias_mm"]), away


def test_a_recording_of_another_plate_size_is_named_and_nothing_is_written(recordings, tmp_path, capsys):
    other = tmp_path / "other"
    reference_plate(1, grid=26, n_notes=2, plate_size_mm=40.0).write(tmp_path / "small.parquet")
    assert main(["synth-recording", "--truth", str(tmp_path / "small.parquet"), "--out", str(other), "--particles",
                 "60", "--plays-per-note", "2", "--size", "256"]) == 0
    out = tmp_path / "pooled.parquet"
    out.write_bytes(b"old model")
    capsys.readouterr()
    assert main(["fit-video", str(recordings / "recs" / "r1"), str(other), "--out", str(out), "--jobs", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"chladni fit-video: error: {other}: its plate size differs from that of "
                   f"{recordings / 'recs' / 'r1'}: pool recordings of one plate")
    assert out.read_bytes() == b"old model"


def test_bad_batches_are_one_line(recordings, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no recordings here")
    r1 = recordings / "recs" / "r1"
    copy = tmp_path / "copy" / "r1"
    shutil.copytree(r1, copy)
    cases = [
        (["track", str(empty), "--out", str(tmp_path / "t.parquet")],
         f"{empty}: is neither a recording folder nor a folder of recordings"),
        (["fit-video", str(r1), str(r1), "--out", str(tmp_path / "p.parquet")], f"{r1}: is given twice"),
        (["track", str(r1), str(copy), "--out", str(tmp_path / "t.parquet")], "recordings must have distinct names"),
        (["fit-video", str(r1), str(tmp_path / "missing"), "--out", str(tmp_path / "p.parquet")],
         "missing: no such recording folder"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, (args, err)
    assert not list(tmp_path.glob("*.parquet"))


def test_an_unreadable_recording_in_a_batch_is_one_line(recordings, tmp_path, capsys):
    """Every recording of a batch is opened before the engine starts: an unreadable video is one line naming it,
    and nothing is written."""
    bad = tmp_path / "recs" / "r9"
    shutil.copytree(recordings / "recs" / "r1", bad)
    for video in bad.glob("*.mp4"):
        video.write_bytes(b"not a video")
    out = tmp_path / "t.parquet"
    assert main(["track", str(recordings / "recs" / "r1"), str(bad), "--out", str(out), "--jobs", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("chladni track: error: ") and "r9" in err[0], err
    assert not out.exists()
