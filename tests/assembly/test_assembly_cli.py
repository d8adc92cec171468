"""`chladni assemble`: the run folder (trajectories with provenance, cost per play, page, animation), the same
numbers for the same seed, and the hostile user: bad shapes and options, missing or corrupt inputs, an output that
is a file or exists, a failure or an interrupt that must leave a pre-existing output byte for byte."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from chladni_models.core.tables import ASSEMBLY_TRAJECTORIES, read_table
from chladni_models.plates.reference import reference_plate
from pipelines.cli import main


@pytest.fixture(scope="module")
def plate(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("assemble") / "plate.parquet"
    reference_plate(2, grid=21, n_notes=10).write(path)
    return path


def run_cli(args: list, capsys) -> tuple[int, str, str]:
    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:  # argparse's own errors (a bad number) exit from the parser
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def base(plate: Path, out: Path, *extra) -> list:
    return ["assemble", "--model", plate, "--shape", "letter_l", "--particles", 6, "--plays", 4, "--frames", 3,
            "--out", out, *extra]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_one_line_error(code: int, err: str, *words: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("chladni assemble: error:"), err
    for word in words:
        assert word in lines[0], (word, err)


def no_leftovers(parent: Path, name: str) -> None:
    assert not [p for p in parent.iterdir() if p.name.startswith(f".{name}.")], list(parent.iterdir())


# ---------------------------------------------------------------- the run folder
@pytest.mark.parametrize("controller", ["acoshape", "planner"])
def test_a_run_writes_the_trajectories_the_cost_and_the_page(plate, tmp_path, capsys, controller):
    out = tmp_path / "run"
    code, stdout, err = run_cli(base(plate, out, "--controller", controller), capsys)
    assert code == 0, err
    assert stdout.strip().splitlines()[-1] == str(out / "index.html")
    assert f"{controller}: 6 particles into letter_l in 4 plays: final RMS" in stdout
    frame, meta = read_table(out / "trajectories.parquet", ASSEMBLY_TRAJECTORIES)
    assert len(frame) == 6 * 5 and list(frame.columns) == list(ASSEMBLY_TRAJECTORIES.columns)
    assert meta["provenance"]["producer"] == "chladni assemble"
    assert meta["provenance"]["sources"][0]["path"] == str(plate)
    assert meta["parameters"]["controller"] == controller and meta["parameters"]["seed"] == 0
    cost = pd.read_csv(out / "cost.csv")
    assert cost["play"].tolist() == list(range(5))
    assert np.allclose(cost["rms_mm"], np.sqrt(cost["cost_mm2"] / cost["in_shape"]))
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert summary["final_rms_mm"] == pytest.approx(cost["rms_mm"].iloc[-1])
    page = (out / "index.html").read_text()
    assert page.count("data:image/png;base64") == 2 and "data:image/gif;base64" in page
    assert "x (mm)" not in page  # the axes are in the images; the page says mm in its words
    assert "aligned targets" in page and f" on {plate.name}</b>" in page  # the lead names the plate
    assert (out / "animation.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    for name in ("configurations.png", "cost.png"):
        assert cv2.imread(str(out / name)) is not None


def test_the_same_seed_gives_the_same_run_and_another_seed_another(plate, tmp_path, capsys):
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        assert run_cli(base(plate, tmp_path / name, "--seed", seed), capsys)[0] == 0
    a, b, c = (read_table(tmp_path / n / "trajectories.parquet", ASSEMBLY_TRAJECTORIES)[0] for n in "abc")
    pd.testing.assert_frame_equal(a, b)
    assert not np.array_equal(a[["x_mm", "y_mm"]].to_numpy(), c[["x_mm", "y_mm"]].to_numpy())


def test_start_positions_from_a_csv_and_a_shape_from_a_png(plate, tmp_path, capsys):
    start = tmp_path / "start.csv"
    start.write_text("x_mm,y_mm\n10,10\n12,30\n30,12\n40,40\n25,25\n")
    mask = np.zeros((40, 40), np.uint8)
    mask[5:35, 5:12] = 255
    mask[28:35, 5:30] = 255
    png = tmp_path / "l.png"
    assert cv2.imwrite(str(png), mask)
    out = tmp_path / "run"
    code, _, err = run_cli(["assemble", "--model", plate, "--shape", png, "--start", start, "--plays", 2,
                            "--frames", 2, "--out", out], capsys)
    assert code == 0, err
    frame = read_table(out / "trajectories.parquet", ASSEMBLY_TRAJECTORIES)[0]
    first = frame[frame["play"] == 0].sort_values("particle")
    assert first[["x_mm", "y_mm"]].to_numpy().tolist() == [[10, 10], [12, 30], [30, 12], [40, 40], [25, 25]]


# ---------------------------------------------------------------- the hostile user
@pytest.mark.parametrize(("extra", "words"), [
    (["--shape", "letter_q"], ["letter_q", "not a built-in shape"]),
    (["--shape", "missing.png"], ["missing.png", "no such shape file"]),
    (["--particles", "1"], ["--particles must be at least 2"]),
    (["--plays", "0"], ["--plays must be at least 1"]),
    (["--frames", "1"], ["--frames must be at least 2"]),
    (["--particles", "20000"], ["--particles 20000: at most 1000"]),
    (["--particles", "900"], ["the shape packs its 900 targets", "closer than a ball's 0.6 mm"]),
    (["--size-mm", "-3"], ["--size-mm", "must be positive"]),
    # A shape larger than the plate (letter_l at 1000 mm), and more plays than memory keeps.
    (["--size-mm", "1000"], ["the shape is 1000 mm across, more than the 50 x 50 mm plate: a smaller size"]),
    (["--size-mm", "60"], ["the shape is 60 mm across, more than the 50 x 50 mm plate"]),
    (["--plays", "100000000"], ["100000000 plays of 6 particles would keep 23.6 GB of trajectories (at most 2 GB)"]),
    (["--controller", "magic"], ["--controller", "magic"]),
])
def test_bad_options_are_one_line_errors(plate, tmp_path, capsys, extra, words):
    args = base(plate, tmp_path / "run")
    for option, value in zip(extra[::2], extra[1::2], strict=True):
        if option in args:
            args[args.index(option) + 1] = value
        else:
            args += [option, value]
    code, _, err = run_cli(args, capsys)
    assert_one_line_error(code, err, *words)
    assert not (tmp_path / "run").exists()


def test_particles_or_a_start_are_needed_and_must_agree(plate, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["assemble", "--model", plate, "--shape", "ring", "--out", out]
    assert_one_line_error(*run_cli(args, capsys)[::2], "--particles")
    start = tmp_path / "start.csv"
    start.write_text("x_mm,y_mm\n10,10\n20,20\n30,30\n")
    assert_one_line_error(*run_cli([*args, "--start", start, "--particles", 4], capsys)[::2], "start.csv",
                          "3 start positions", "--particles is 4")
    start.write_text("x_mm,y_mm\n10,10\n20,60\n")
    assert_one_line_error(*run_cli([*args, "--start", start], capsys)[::2], "start.csv", "off the")
    start.write_text("x,y\n10,10\n20,20\n")
    assert_one_line_error(*run_cli([*args, "--start", start], capsys)[::2], "start.csv", "x_mm")
    start.write_text("x_mm,y_mm\n10,10\nnan,20\n")
    assert_one_line_error(*run_cli([*args, "--start", start], capsys)[::2], "start.csv")
    assert_one_line_error(*run_cli([*args, "--start", tmp_path / "none.csv"], capsys)[::2], "none.csv")
    assert not out.exists()


def test_corrupt_or_missing_inputs_name_the_file(plate, tmp_path, capsys):
    out = tmp_path / "run"
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not an image at all")
    args = base(plate, out)
    args[args.index("--shape") + 1] = broken
    assert_one_line_error(*run_cli(args, capsys)[::2], "broken.png")
    bad_model = tmp_path / "model.parquet"
    bad_model.write_bytes(b"PAR1 garbage")
    assert_one_line_error(*run_cli(base(bad_model, out), capsys)[::2], "model.parquet")
    assert_one_line_error(*run_cli(base(tmp_path / "absent.parquet", out), capsys)[::2], "absent.parquet")
    folder_shape = tmp_path / "shape.png"
    folder_shape.mkdir()
    args[args.index("--shape") + 1] = folder_shape
    assert_one_line_error(*run_cli(args, capsys)[::2], "shape.png", "folder")
    assert not out.exists()


def test_an_output_that_is_a_file_or_exists_is_refused_before_any_work(plate, tmp_path, capsys):
    file_out = tmp_path / "run.txt"
    file_out.write_text("keep me")
    assert_one_line_error(*run_cli(base(plate, file_out), capsys)[::2], "run.txt", "is a file")
    assert file_out.read_text() == "keep me"
    out = tmp_path / "run"
    assert run_cli(base(plate, out), capsys)[0] == 0
    before = snapshot(out)
    assert_one_line_error(*run_cli(base(plate, out), capsys)[::2], "run", "--force")
    assert snapshot(out) == before
    # --force with a bad model: the old run survives byte for byte.
    assert_one_line_error(*run_cli(base(tmp_path / "absent.parquet", out, "--force"), capsys)[::2], "absent")
    assert snapshot(out) == before
    # --force that succeeds replaces it.
    assert run_cli(base(plate, out, "--force", "--seed", 9), capsys)[0] == 0
    assert snapshot(out) != before
    no_leftovers(tmp_path, "run")


@pytest.mark.parametrize("where", ["rollout", "writing"])
def test_an_interrupt_leaves_nothing_new_and_the_old_run_intact(plate, tmp_path, capsys, monkeypatch, where):
    out = tmp_path / "run"
    assert run_cli(base(plate, out), capsys)[0] == 0
    before = snapshot(out)
    import chladni_models.assembly.report as report
    import chladni_models.assembly.run as run_module

    def interrupt(*_args, **_kwargs):
        raise KeyboardInterrupt

    if where == "rollout":
        monkeypatch.setattr(run_module, "rollout_assembly", interrupt)
    else:
        monkeypatch.setattr(report, "write_animation", interrupt)
    code, _, err = run_cli(base(plate, out, "--force", "--seed", 3), capsys)
    assert code == 130, err
    assert snapshot(out) == before
    no_leftovers(tmp_path, "run")
    fresh = tmp_path / "fresh"
    assert run_cli(base(plate, fresh), capsys)[0] == 130
    assert not fresh.exists()
    no_leftovers(tmp_path, "fresh")


def test_json_prints_the_parameters_and_measures(plate, tmp_path, capsys):
    code, stdout, err = run_cli(base(plate, tmp_path / "run", "--json"), capsys)
    assert code == 0, err
    doc = json.loads(stdout)
    assert doc["particles"] == 6 and doc["plays"] == 4 and doc["report"].endswith("index.html")
    assert set(doc) >= {"final_rms_mm", "within_1mm_fraction", "dropped", "lost", "plays_to_1mm", "plan_ms_median"}


def test_without_pillow_the_animation_is_an_mp4_by_opencv(plate, tmp_path, capsys, monkeypatch):
    from matplotlib import animation

    monkeypatch.setattr(animation.PillowWriter, "isAvailable", classmethod(lambda cls: False))
    out = tmp_path / "run"
    assert run_cli(base(plate, out), capsys)[0] == 0
    assert not (out / "animation.gif").exists()
    video = cv2.VideoCapture(str(out / "animation.mp4"))
    try:
        frames = 0
        while video.read()[0]:
            frames += 1
    finally:
        video.release()
    assert frames == 3
    assert 'href="animation.mp4"' in (out / "index.html").read_text()


def test_a_mask_too_large_to_draw_targets_from_is_refused_at_once(plate, tmp_path, capsys):
    import cv2

    mask = np.zeros((1001, 1000), np.uint8)
    mask[100:900, 100:900] = 255
    cv2.imwrite(str(tmp_path / "big.png"), mask)
    code, _, err = run_cli([*base(plate, tmp_path / "run"), "--shape", str(tmp_path / "big.png")], capsys)
    assert_one_line_error(code, err, "big.png: is 1000 x 1001 px; a mask has at most 1,000,000 pixels")
    assert err.count("big.png") == 1 and not (tmp_path / "run").exists()


def test_sigterm_while_the_animation_is_written_waits_for_the_writer_and_keeps_the_old_run(plate, tmp_path, capsys,
                                                                                         monkeypatch):
    import os
    import signal

    from matplotlib import animation

    out = tmp_path / "run"
    assert run_cli(base(plate, out), capsys)[0] == 0
    before = snapshot(out)
    saves = []
    real_save = animation.Animation.save

    def save_then_terminated(self, *args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # arrives inside the writer
        real_save(self, *args, **kwargs)      # which finishes its file: no traceback from inside matplotlib
        saves.append(True)

    monkeypatch.setattr(animation.Animation, "save", save_then_terminated)
    code, _, err = run_cli(base(plate, out, "--force", "--seed", 3), capsys)
    assert code == 143 and err.strip().splitlines() == ["chladni assemble: terminated"], err
    assert saves == [True] and snapshot(out) == before
    no_leftovers(tmp_path, "run")


def test_compare_runs_the_other_controller_on_the_same_draws_and_shows_both(plate, tmp_path, capsys):
    out, alone = tmp_path / "run", tmp_path / "alone"
    assert run_cli([*base(plate, out), "--controller", "planner", "--compare"], capsys)[0] == 0
    assert run_cli([*base(plate, alone), "--controller", "acoshape"], capsys)[0] == 0
    # The other run is the one `--controller acoshape` makes on its own: the same start, noise and notes.
    pd.testing.assert_frame_equal(pd.read_parquet(out / "compare" / "trajectories.parquet"),
                                  pd.read_parquet(alone / "trajectories.parquet"))
    doc = json.loads((out / "summary.json").read_text())
    assert doc["compare"]["parameters"]["controller"] == "acoshape"
    theirs = json.loads((alone / "summary.json").read_text())["summary"]
    timing = {k for k in theirs if k.startswith(("plan_ms", "plan_cpu_ms"))}  # the clock differs, not the run
    assert {k: v for k, v in doc["compare"]["summary"].items() if k not in timing} == \
        {k: v for k, v in theirs.items() if k not in timing}
    page = (out / "index.html").read_text()
    assert "<h2>Side by side</h2>" in page and 'href="compare/index.html"' in page
    assert page.count("<td>") >= 10 and "acoshape" in page and "planner" in page
    code, _, err = run_cli([*base(plate, tmp_path / "rig"), "--compare", "--rig", "rig.json"], capsys)
    assert_one_line_error(code, err, "--compare replays the same start and plate noise, which a rig cannot")
