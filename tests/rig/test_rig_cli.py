"""`chladni rig check` and `chladni control`: on the shipped virtual rig and on small ones, and against hostile use
(bad options, missing or corrupt inputs, outputs that are folders or exist, interrupts)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from test_rig_support import plate_file, rig_doc, write_rig

from chladni_models.recordings.folder import open_recording
from pipelines.cli import main

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "virtual-rig.json"


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str, code: int, *parts: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, err
    for part in parts:
        assert part in lines[0], lines[0]


# ---------------------------------------------------------------------------------------------- rig check
def test_rig_check_on_the_shipped_virtual_rig(tmp_path, capsys):
    out = tmp_path / "check.png"
    code, text, _ = run_cli(capsys, "rig", "check", EXAMPLE, "--out", out, "--frames", "4", "--json")
    assert code == 0
    report = json.loads(text)
    assert report["particles_found"] == 3 and report["frame_px"] == [1024, 1024] and report["tone"] == "D8"
    np.testing.assert_allclose(sorted(report["particles_mm"]), [[10, 10], [25, 25], [40, 10]], atol=0.1)
    assert report["fps"] > 0 and report["detect_ms_median"] > 0 and report["track_ms_median"] > 0
    image = cv2.imread(str(out))
    assert image.shape == (1024, 1024, 3)
    # The outline is drawn in green and the balls circled in red.
    assert ((image[..., 1] > 150) & (image[..., 2] < 50)).sum() > 2000
    assert ((image[..., 2] > 200) & (image[..., 1] < 50)).sum() > 50


def test_rig_check_text_report_and_placed_particles(tmp_path, capsys):
    rig = write_rig(tmp_path)
    code, text, _ = run_cli(capsys, "rig", "check", rig, "--out", tmp_path / "c.png", "--frames", "3",
                            "--particles", "20,20", "--note", "A6")
    assert code == 0
    assert "particles on the plate: 1: (" in text and "test tone A6 (1760.00 Hz) on the null output" in text


@pytest.mark.parametrize(("args", "parts"), [
    (["--frames", "1"], ["--frames must be at least 2, got 1"]),
    (["--frames", "100000000"], ["--frames must be at most 1000 (the check keeps every frame), got 100000000"]),
    # The option is wrong, not rig.json: the message starts with the option.
    (["--note", "H9"], ["error: --note: unknown note 'H9'", "(the notes of", "rig.json)"]),
    (["--particles", "60,10"], ["--particles: (60, 10) is off the 50x50 mm plate"]),
    (["--out", "check.jpg"], ["check.jpg: the check image is a PNG"]),
])
def test_rig_check_bad_options(tmp_path, capsys, monkeypatch, args, parts):
    monkeypatch.chdir(tmp_path)
    rig = write_rig(tmp_path)
    code, _, err = run_cli(capsys, "rig", "check", rig, *args)
    one_line_error(err, code, *parts)


def test_rig_check_bad_inputs_and_outputs_keep_what_exists(tmp_path, capsys):
    rig = write_rig(tmp_path)
    out = tmp_path / "old.png"
    out.write_bytes(b"old picture")
    for bad, parts in [(tmp_path / "absent.json", ["absent.json: no such file"]),
                       (tmp_path / "corrupt.json", ["corrupt.json: not valid JSON"])]:
        (tmp_path / "corrupt.json").write_text("{camera")
        code, _, err = run_cli(capsys, "rig", "check", bad, "--out", out)
        one_line_error(err, code, *parts)
    code, _, err = run_cli(capsys, "rig", "check", rig, "--out", out, "--note", "nope")
    one_line_error(err, code, "nope")
    assert out.read_bytes() == b"old picture"
    code, _, err = run_cli(capsys, "rig", "check", rig, "--out", tmp_path)
    one_line_error(err, code, "is a folder")
    opencv = write_rig(tmp_path, rig_doc(camera={"backend": "opencv", "device": 0, "fps": 42},
                                         corners_px=[[0, 0], [100, 0], [100, 100], [0, 100]]), "real.json")
    code, _, err = run_cli(capsys, "rig", "check", opencv, "--out", out, "--particles", "1,1")
    one_line_error(err, code, "--particles places balls on a virtual plate")
    code, _, err = run_cli(capsys, "rig", "check", opencv, "--out", out)
    one_line_error(err, code, "real.json: camera 0: OpenCV cannot open it")
    assert out.read_bytes() == b"old picture"
    with pytest.raises(SystemExit) as info:
        main(["rig", "verify", str(rig)])
    assert info.value.code == 2 and "invalid choice: 'verify'" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- control
@pytest.fixture(scope="module")
def plate(tmp_path_factory) -> Path:
    return plate_file(tmp_path_factory.mktemp("plate"))


def test_control_with_greedy_on_the_shipped_virtual_rig(tmp_path, capsys, plate):
    session = tmp_path / "session"
    code, text, _ = run_cli(capsys, "control", "--rig", EXAMPLE, "--controller", "greedy", "--model", plate,
                            "--start", "10,10", "--target", "40,10", "--session", session, "--json")
    assert code == 0
    summary = json.loads(text)
    assert summary["success_rate"] == 1.0 and summary["rollouts"] == 1
    assert summary["session_plays"] == summary["plays_per_episode"][0] > 10
    assert 0 < summary["latency_ms_median"] <= summary["latency_ms_p99"]
    assert len(open_recording(session).plays) == summary["session_plays"]
    # Planning on the rig's own plate: every play checked, no alarm.
    assert summary["model_check"]["plays_checked"] == summary["session_plays"]
    assert not summary["model_check"]["mismatch"]
    # The summary names what the session was made of.
    from chladni_models.core.fileio import sha256_file
    from chladni_models.plates.model import PlateModel

    assert summary["rig_sha256"] == sha256_file(EXAMPLE) and summary["policy_sha256"] is None
    assert summary["model_sha256"] == PlateModel.read(plate).fingerprint()
    # And so does the session itself, for whoever refits from it.
    recorded = json.loads((session / "recording.json").read_text())
    assert (recorded["rig_sha256"], recorded["model_sha256"]) == (summary["rig_sha256"], summary["model_sha256"])
    assert recorded["policy_sha256"] is None


def test_control_text_summary_episodes_and_dp(tmp_path, capsys, plate):
    rig = write_rig(tmp_path)
    code, text, _ = run_cli(capsys, "control", "--rig", rig, "--controller", "dp", "--model", plate, "--dp-grid",
                            "101", "--start", "10,10", "--target", "16,10", "--episodes", "2", "--session",
                            tmp_path / "s")
    assert code == 0
    assert "2 episode(s), success 100%" in text and "loop latency (frame to note) median" in text
    assert f"session recorded in {tmp_path / 's'}" in text
    # With what it takes on disk, counted from the folder.
    size = sum(p.stat().st_size for p in (tmp_path / "s").rglob("*") if p.is_file())
    assert re.search(rf"\d+ plays, {size / 1e6:.0f} MB;", text) if size >= 1e6 else f"{size / 1e3:.0f} kB;" in text
    tracker = pd.read_csv(tmp_path / "s" / "tracker.csv")
    assert set(tracker["episode"]) == {0, 1}


def test_control_with_a_trained_policy(tmp_path, capsys, plate):
    run = tmp_path / "run"
    assert main(["train", "--model", str(plate), "--start", "10,10", "--target", "13,10", "--episodes", "2",
                 "--max-plays", "10", "--out", str(run)]) == 0
    capsys.readouterr()
    rig = write_rig(tmp_path)
    code, text, _ = run_cli(capsys, "control", "--rig", rig, "--policy", run, "--target", "13,10", "--max-plays",
                            "20", "--session", tmp_path / "s", "--json")
    assert code == 0
    summary = json.loads(text)
    assert summary["chooser"] == f"policy {run}" and summary["start_mm"] == [[10.0, 10.0]]
    assert summary["session_plays"] == sum(summary["plays_per_episode"])
    assert summary["policy_sha256"] == json.loads((run / "policy.json").read_text())["weights"]["sha256"]
    code, _, err = run_cli(capsys, "control", "--rig", rig, "--policy", run, "--target", "40,10", "--session",
                           tmp_path / "s2")
    one_line_error(err, code, "--target: the policy in", "was trained for target [[13.0, 10.0]] mm")
    assert not (tmp_path / "s2").exists()


@pytest.mark.parametrize(("args", "parts"), [
    (["--controller", "greedy", "--start", "10,10"], ["--controller greedy needs --model"]),
    (["--controller", "greedy", "--model", "PLATE"], ["--controller greedy needs --start"]),
    (["--controller", "greedy", "--model", "PLATE", "--start", "10,10", "--episodes", "0"],
     ["--episodes must be at least 1, got 0"]),
    (["--controller", "greedy", "--model", "PLATE", "--start", "10,10", "--max-plays", "301"],
     ["--max-plays 301 is above the rig's safety.max_plays_per_episode 300"]),
    (["--controller", "greedy", "--model", "PLATE", "--start", "10,10;20,20"],
     ["--start/--target: start has 2 positions for 1 targets"]),
    (["--controller", "greedy", "--model", "PLATE", "--start", "70,10"],
     ["--start/--target: start positions must lie on the 50x50 mm plate"]),
    (["--controller", "dp", "--model", "PLATE", "--start", "10,10;20,20", "--target", "30,10;40,10"],
     ["the dp controller moves one particle"]),
    (["--controller", "greedy", "--model", "ABSENT", "--start", "10,10"], ["absent.parquet"]),
    (["--policy", "ABSENT"], ["absent_run"]),
])
def test_control_bad_options(tmp_path, capsys, plate, args, parts):
    rig = write_rig(tmp_path)
    argv = [a.replace("PLATE", str(plate)).replace("ABSENT", str(tmp_path / ("absent_run" if "--policy" in args
                                                                               else "absent.parquet")))
            for a in args]
    if "--target" not in argv:
        argv += ["--target", "40,10"]
    code, _, err = run_cli(capsys, "control", "--rig", rig, *argv, "--session", tmp_path / "s")
    one_line_error(err, code, *parts)
    assert not (tmp_path / "s").exists()


def test_control_refuses_both_choosers_and_an_existing_session(tmp_path, capsys, plate):
    rig = write_rig(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(["control", "--rig", str(rig), "--controller", "greedy", "--policy", "x", "--target", "40,10"])
    assert info.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    session = tmp_path / "taken"
    session.mkdir()
    (session / "keep.txt").write_text("mine")
    code, _, err = run_cli(capsys, "control", "--rig", rig, "--controller", "greedy", "--model", plate, "--start",
                           "10,10", "--target", "40,10", "--session", session)
    one_line_error(err, code, "taken: exists")
    assert (session / "keep.txt").read_text() == "mine" and len(list(session.iterdir())) == 1
    code, _, err = run_cli(capsys, "control", "--rig", rig, "--controller", "greedy", "--model", plate, "--start",
                           "10,10", "--target", "40,10", "--session", tmp_path / "rig.json")
    one_line_error(err, code, "rig.json: is a file")


def interrupt_play(monkeypatch, at: int) -> None:
    """Ctrl-C during the virtual rig's ``at``-th play (1-based)."""
    from chladni_models.rig.virtual import VirtualOutput

    original = VirtualOutput.play
    count = {"n": 0}

    def interrupted(self, note_index):
        count["n"] += 1
        if count["n"] == at:
            raise KeyboardInterrupt
        original(self, note_index)

    monkeypatch.setattr(VirtualOutput, "play", interrupted)


def test_control_interrupted_keeps_the_session_to_the_last_play(tmp_path, capsys, plate, monkeypatch):
    interrupt_play(monkeypatch, 6)
    session = tmp_path / "s"
    code, _, _ = run_cli(capsys, "control", "--rig", write_rig(tmp_path), "--controller", "greedy", "--model", plate,
                         "--start", "10,10", "--target", "40,10", "--session", session)
    assert code == 130
    assert len(open_recording(session).plays) == 5


def test_control_on_a_rig_without_particles_says_so(tmp_path, capsys, plate, monkeypatch):
    """A real-style rig whose camera sees no ball asks the operator; without a terminal that is a one-line error."""
    from chladni_models.rig import VirtualRig

    monkeypatch.setattr(VirtualRig, "_place", lambda self, xy, rng: self._ask(xy))
    code, _, err = run_cli(capsys, "control", "--rig", write_rig(tmp_path), "--controller", "greedy", "--model",
                           plate, "--start", "10,10", "--target", "40,10", "--session", tmp_path / "s")
    one_line_error(err, code, "the rig needs an operator (place particle 0 at (10.0, 10.0) mm)")
    assert not (tmp_path / "s").exists()


def test_rig_check_interrupted_keeps_the_old_png(tmp_path, capsys, monkeypatch):
    from chladni_models.rig.virtual import VirtualCamera

    out = tmp_path / "check.png"
    out.write_bytes(b"old picture")
    original = VirtualCamera.grab
    count = {"n": 0}

    def interrupted(self):
        count["n"] += 1
        if count["n"] == 3:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(VirtualCamera, "grab", interrupted)
    code, _, _ = run_cli(capsys, "rig", "check", write_rig(tmp_path), "--out", out, "--frames", "5")
    assert code == 130 and out.read_bytes() == b"old picture"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_control_on_a_camera_that_cannot_open_leaves_no_session(tmp_path, capsys, plate):
    rig = write_rig(tmp_path, rig_doc(camera={"backend": "opencv", "device": 7, "fps": 42},
                                      corners_px=[[0, 0], [100, 0], [100, 100], [0, 100]],
                                      signal={"backend": "null", "sample_rate_hz": 96000, "amplitude": 0.5}))
    code, _, err = run_cli(capsys, "control", "--rig", rig, "--controller", "greedy", "--model", plate, "--start",
                           "10,10", "--target", "40,10", "--session", tmp_path / "s")
    one_line_error(err, code, "rig.json: camera 7: OpenCV cannot open it")
    assert not (tmp_path / "s").exists()


# ---------------------------------------------------------------------------------------------- assemble --rig
def test_assemble_on_a_virtual_rig_writes_the_run_and_the_session(tmp_path, capsys, plate):
    rig = write_rig(tmp_path)
    runs = []
    for name in ("a", "b"):
        session = tmp_path / f"session_{name}"
        code, text, err = run_cli(capsys, "assemble", "--rig", rig, "--model", plate, "--shape", "ring",
                                  "--particles", 8, "--plays", 6, "--frames", 3, "--session", session, "--out",
                                  tmp_path / f"run_{name}", "--json")
        assert code == 0, err
        summary = json.loads(text)
        assert summary["rig"] == str(rig) and summary["session"] == str(session) and summary["noise"] == "the rig's"
        assert summary["session_plays"] == 6 == len(open_recording(session).plays)
        assert summary["latency_ms_p99"] > 0
        page = (tmp_path / f"run_{name}" / "index.html").read_text()
        assert "played on the rig" in page and str(session) in page
        traj = pd.read_parquet(tmp_path / f"run_{name}" / "trajectories.parquet")
        assert sorted(traj["play"].unique()) == list(range(7)) and traj["particle"].nunique() == 8
        runs.append(traj)
    # The same seed on the same virtual rig gives the same run; the plays are the rig's, not the simulator's.
    pd.testing.assert_frame_equal(runs[0], runs[1])
    code, _, _ = run_cli(capsys, "assemble", "--model", plate, "--shape", "ring", "--particles", 8, "--plays", 6,
                         "--frames", 3, "--out", tmp_path / "simulated")
    assert code == 0
    simulated = pd.read_parquet(tmp_path / "simulated" / "trajectories.parquet")
    assert np.allclose(simulated[simulated["play"] == 0][["x_mm", "y_mm"]], runs[0][runs[0]["play"] == 0][["x_mm",
                       "y_mm"]], atol=0.15)  # the rig placed them at the seed's start (as tracked at 7.7 px/mm)
    assert not np.allclose(simulated[["x_mm", "y_mm"]], runs[0][["x_mm", "y_mm"]], atol=1e-3)


@pytest.mark.parametrize(("extra", "parts"), [
    (["--plays", "301"], ["--plays 301", "safety.max_plays_per_episode 300"]),
    (["--session", "s"], ["--session", "give --rig"]),
])
def test_assemble_on_a_rig_bad_options(tmp_path, capsys, plate, extra, parts):
    rig = [] if "--session" in extra else ["--rig", write_rig(tmp_path)]
    code, _, err = run_cli(capsys, "assemble", *rig, "--model", plate, "--shape", "ring", "--particles", 8,
                           "--out", tmp_path / "run", *extra)
    one_line_error(err, code, *parts)
    assert not (tmp_path / "run").exists() and not (tmp_path / "s").exists()


def test_assemble_on_a_rig_refuses_a_model_of_other_notes_and_an_existing_session(tmp_path, capsys):
    from chladni_models.plates.reference import reference_plate

    rig = write_rig(tmp_path)
    small = tmp_path / "small.parquet"
    reference_plate(0, grid=11, n_notes=6).write(small)
    code, _, err = run_cli(capsys, "assemble", "--rig", rig, "--model", small, "--shape", "ring", "--particles", 8,
                           "--out", tmp_path / "run", "--session", tmp_path / "s")
    one_line_error(err, code, "the rig plays 52 notes but the plate model small.parquet has 6")
    taken = tmp_path / "taken"
    taken.mkdir()
    code, _, err = run_cli(capsys, "assemble", "--rig", rig, "--model", small, "--shape", "ring", "--particles", 8,
                           "--out", tmp_path / "run", "--session", taken)
    one_line_error(err, code, "taken: exists")
    assert not (tmp_path / "run").exists() and list(taken.iterdir()) == []


def test_assemble_on_a_rig_interrupted_keeps_the_old_run_and_the_session_to_the_last_play(tmp_path, capsys, plate,
                                                                                          monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    (out / "index.html").write_text("the old run")
    interrupt_play(monkeypatch, 4)
    session = tmp_path / "s"
    code, _, _ = run_cli(capsys, "assemble", "--rig", write_rig(tmp_path), "--model", plate, "--shape", "ring",
                         "--particles", 8, "--plays", 6, "--session", session, "--out", out, "--force")
    assert code == 130
    assert len(open_recording(session).plays) == 3
    assert [p.name for p in out.iterdir()] == ["index.html"] and (out / "index.html").read_text() == "the old run"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # nothing left aside


# ---------------------------------------------------------------------------------------------- notes by frequency
def _rig_of_other_notes(folder: Path) -> Path:
    """The virtual rig with 52 notes four semitones above the chromatic scale from C6 (E6 ...): as many notes as
    every plate model here, none of them the same."""
    from chladni_models.core.notes import chromatic_notes

    higher = chromatic_notes(56).iloc[4:]
    doc = rig_doc()
    doc["notes"] = [{"note": i, "name": row["name"], "frequency_hz": float(row["frequency_hz"])}
                    for i, (_, row) in enumerate(higher.iterrows())]
    return write_rig(folder, doc, "other-notes.json")


@pytest.mark.parametrize("command", ["control-greedy", "control-policy", "assemble", "train"])
def test_a_model_or_policy_of_other_notes_than_the_rig_s_is_refused_before_the_rig_opens(command, tmp_path, capsys,
                                                                                         plate):
    rig = _rig_of_other_notes(tmp_path)
    session = tmp_path / "session"
    if command == "control-policy":
        run = tmp_path / "run"
        assert main(["train", "--model", str(plate), "--start", "10,10", "--target", "13,10", "--episodes", "1",
                     "--max-plays", "5", "--eval-every", "0", "--out", str(run)]) == 0
        capsys.readouterr()
        args = ["control", "--rig", rig, "--policy", run, "--target", "13,10"]
        theirs = f"the policy in {run} was trained on note 0 (C6) at 1046.5 Hz"
    else:
        args = {"control-greedy": ["control", "--rig", rig, "--controller", "greedy", "--model", plate, "--start",
                                   "10,10", "--target", "40,10"],
                "assemble": ["assemble", "--rig", rig, "--model", plate, "--shape", "ring", "--particles", 8,
                             "--out", tmp_path / "out"],
                "train": ["train", "--rig", rig, "--model", plate, "--start", "10,10", "--target", "40,10",
                          "--episodes", "1", "--out", tmp_path / "out"]}[command]
        theirs = "the plate model plate.parquet has note 0 (C6) at 1046.5 Hz"
    code, _, err = run_cli(capsys, *args, "--session", session)
    one_line_error(err, code, "other-notes.json: the rig plays note 0 (E6) at 1318.51 Hz but", theirs,
                   "notes are matched by frequency")
    assert not session.exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize("frequency", [-1046.5, None, 0.0])
def test_a_rig_note_without_a_positive_frequency_is_refused(frequency, tmp_path, capsys):
    doc = rig_doc()
    doc["notes"] = [{"note": 0, "name": "C6", "frequency_hz": frequency}]
    code, _, err = run_cli(capsys, "rig", "check", write_rig(tmp_path, doc), "--frames", 2)
    one_line_error(err, code, "rig.json", "note 'C6' needs a positive frequency_hz")


# ---------------------------------------------------------------------------------------------- is the plate the model?
def test_control_on_a_model_of_another_plate_warns_within_tens_of_plays_and_can_stop(tmp_path, capsys, caplog):
    other = plate_file(tmp_path, seed=3, name="plate3.parquet")  # the shipped virtual rig is reference plate 0
    args = ["control", "--rig", EXAMPLE, "--controller", "greedy", "--model", other, "--start", "10,10",
            "--target", "40,10", "--max-plays", "60", "--json"]
    code, text, err = run_cli(capsys, *args, "--session", tmp_path / "s1")
    assert code == 0
    check = json.loads(text)["model_check"]
    assert check["mismatch"] and check["first_alarm_play"] <= 40 and check["plays_checked"] == 60
    warnings = [r.getMessage() for r in caplog.records if "does not behave like the model" in r.getMessage()]
    assert len(warnings) == 1 and "plate3.parquet" in warnings[0]
    code, _, err = run_cli(capsys, *args, "--session", tmp_path / "s2", "--stop-on-mismatch")
    one_line_error(err, code, "the plate does not behave like the model plate3.parquet",
                   "stopped (--stop-on-mismatch)")
    plays = len(open_recording(tmp_path / "s2").plays)  # the session is kept, to its last play
    assert plays == check["first_alarm_play"]


@pytest.mark.parametrize("frame_px", [200000, 63])
def test_a_virtual_frame_beyond_memory_or_too_small_is_refused_in_one_line(frame_px, tmp_path, capsys):
    code, _, err = run_cli(capsys, "rig", "check", write_rig(tmp_path, rig_doc(**{"camera.frame_px": frame_px})),
                           "--frames", 2)
    one_line_error(err, code, "rig.json", "'camera.frame_px' must be 64-8192 px", f"got {frame_px}")
