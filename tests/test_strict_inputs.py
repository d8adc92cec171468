"""Strict inputs: every corruption of a plate model is refused with one line naming the file and the column (library
and `chladni info`), a model without data is handled by everything that reads it, and the values that used to reach
the library unchecked (`--dp-grid`, an episode's start, NaN tracks, note names) are refused where they are given."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import scipy.io

import chladni_models.simulation.simulator as simulator_module
from chladni_models import InputError, PlateModel
from chladni_models.core.fileio import METADATA_KEY
from chladni_models.core.notes import chromatic_notes, parse_note, resolve_notes
from chladni_models.core.tables import PLATE_FIELDS
from chladni_models.fitting.samples import extract_samples
from chladni_models.plates.reference import reference_plate
from chladni_models.recordings.folder import pair_filename
from chladni_models.simulation.controllers import GreedyController, make_controller
from chladni_models.simulation.dp import DPController
from chladni_models.simulation.env import PlateEnv
from chladni_models.simulation.simulator import Simulator
from pipelines.cli import main

TARGET = (40.0, 30.0)


def small_model() -> PlateModel:
    """Three notes on an 11 x 9 grid over a 50 x 40 mm plate; every node has data (n_samples 7)."""
    x, y = np.linspace(0.0, 50.0, 11), np.linspace(0.0, 40.0, 9)
    gx, gy = np.meshgrid(x, y)
    k = np.arange(3)[:, None, None]
    dx = 0.01 * gx[None] + 0.1 * k
    dy = -0.02 * gy[None] + 0.05 * k
    std = np.full(dx.shape, 0.02)
    return PlateModel(x, y, dx, dy, std, 1.5 * std, n_samples=np.full(dx.shape, 7), se_dx_mm=std / 10,
                      se_dy_mm=std / 20, plate_size_mm=(50.0, 40.0), notes=chromatic_notes(3))


def empty_model() -> PlateModel:
    """The small model with no node with data: every field NaN, n_samples 0 (valid per the format)."""
    model = small_model()
    for name in PLATE_FIELDS:
        model.fields[name][:] = np.nan
    model.n_samples[:] = 0
    return model


# ---------------------------------------------------------------------------------------------- corruptions
def _set(table: pa.Table, name: str, values, type=None) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, pa.array(values, type=type))


def _changed(table: pa.Table, name: str, change) -> pa.Table:
    """``table`` with column ``name`` (as float64) changed in place by ``change(values)``."""
    values = table[name].to_numpy().astype(float)
    change(values)
    return _set(table, name, values)


def _at(row: int, value: float):
    def change(values: np.ndarray) -> None:
        values[row] = value
    return change


def _squeeze_x(values: np.ndarray) -> None:
    """Moves the second x node to 1e-9 mm beside the first: a full grid with two nodes 1e-9 mm apart."""
    nodes = np.unique(values)
    values[values == nodes[1]] = nodes[0] + 1e-9


def _meta(change):
    def corrupt(table: pa.Table, meta: dict):
        change(meta)
        return table, meta
    return corrupt


def _column(name: str, change=None, values=None, type=None):
    def corrupt(table: pa.Table, meta: dict):
        if values is not None:
            return _set(table, name, values(table.num_rows), type), meta
        return _changed(table, name, change), meta
    return corrupt


def _move_row_to_note_0(table: pa.Table, meta: dict):
    """Node (0, 0) of note 1 relabelled as note 0: note 0 has it twice, note 1 not at all (row count unchanged)."""
    note = table["note"].to_numpy().copy()
    frequency = table["frequency_hz"].to_numpy().copy()
    note[11 * 9], frequency[11 * 9] = 0, frequency[0]
    return _set(_set(table, "note", note), "frequency_hz", frequency), meta


def _plate(meta: dict) -> None:
    meta["plate"]["width_mm"] = float("inf")


CORRUPTIONS = {
    "metadata is a list": (lambda t, m: (t, [1, 2]), r"metadata must be a JSON object, got list"),
    "metadata without plate": (_meta(lambda m: m.pop("plate")), r"plate-model metadata lacks plate"),
    "infinite plate width": (_meta(_plate), r"plate\.width_mm must be a positive number, got inf"),
    "grid.nx not a number": (_meta(lambda m: m["grid"].update(nx="eleven")), r"grid\.nx must be a whole number"),
    "notes not a list": (_meta(lambda m: m.update(notes={"C6": 1})), r"notes must be a non-empty list"),
    "note table without amplitude": (_meta(lambda m: [n.pop("amplitude") for n in m["notes"]]),
                                     r"note table lacks column\(s\) amplitude"),
    "note table frequency inf": (_meta(lambda m: m["notes"][1].update(frequency_hz=float("inf"))),
                                 r"note table: frequency_hz of note 1 \(C#6\) is inf"),
    "note table duration negative": (_meta(lambda m: m["notes"][2].update(duration_ms=-500.0)),
                                     r"note table: duration_ms of note 2 \(D6\) is -500"),
    "provenance a list": (_meta(lambda m: m.update(provenance=["chladni fit"])),
                          r"provenance must be a JSON object, got list"),
    "dx_mm not numeric": (_column("dx_mm", values=lambda n: ["a"] * n), r"column dx_mm must hold numbers"),
    "n_samples boolean": (_column("n_samples", values=lambda n: [True] * n), r"column n_samples must hold numbers"),
    "note not whole": (_column("note", _at(3, 0.5)), r"column note holds 0\.5 at row 3 \(note 0\.5, x_mm 15, "
                                                     r"y_mm 0\): it must hold whole numbers"),
    "negative std_x_mm": (_column("std_x_mm", _at(5, -1.0)),
                          r"column std_x_mm holds -1 at row 5 \(note 0, x_mm 25, y_mm 0\): a standard deviation"),
    "negative se_dy_mm": (_column("se_dy_mm", _at(7, -0.1)), r"column se_dy_mm holds -0\.1 at row 7"),
    "inf in dy_mm": (_column("dy_mm", _at(5, np.inf)), r"column dy_mm holds inf at row 5"),
    "-inf in se_dx_mm": (_column("se_dx_mm", _at(5, -np.inf)), r"column se_dx_mm holds -inf at row 5"),
    "NaN n_samples": (_column("n_samples", _at(5, np.nan)), r"column n_samples holds nan at row 5 .*whole numbers"),
    "n_samples below -1": (_column("n_samples", _at(6, -2.0)), r"column n_samples holds -2 at row 6"),
    "NaN dx_mm at a node with data": (_column("dx_mm", _at(4, np.nan)),
                                      r"column dx_mm holds nan at row 4 .*only a node without data \(n_samples 0\) "
                                      r"may be NaN, and this one's n_samples is 7"),
    "NaN x_mm": (_column("x_mm", _at(4, np.nan)), r"column x_mm holds nan at row 4"),
    "x_mm off the plate": (_column("x_mm", lambda v: v.__setitem__(v == 50.0, 60.0)),
                           r"column x_mm holds 60 at row 10 .* must lie on the plate \[0, 50\] mm"),
    "nodes 1e-9 mm apart": (_column("x_mm", _squeeze_x), r"column x_mm: grid nodes 0 and 1e-09 mm are only 1e-09 mm "
                                                         r"apart; nodes must be at least 0\.05 mm"),
    "frequency_hz off its note": (_column("frequency_hz", _at(0, 999.0)),
                                  r"column frequency_hz holds 999 at row 0 .*note table"),
    "a node of note 1 moved to note 0": (_move_row_to_note_0, r"do not form the same full grid for every note"),
}


@pytest.fixture(scope="module")
def good_path(tmp_path_factory):
    return small_model().write(tmp_path_factory.mktemp("strict") / "good.parquet")


def write_corrupt(good_path, folder, name: str):
    """The good model's file with corruption ``name`` applied (table and metadata via pyarrow)."""
    table = pq.read_table(good_path)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    table, meta = CORRUPTIONS[name][0](table, meta)
    path = folder / "bad.parquet"
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()}), path)
    return path


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_a_corrupt_model_is_refused_naming_the_file_and_the_column(good_path, tmp_path, name):
    path = write_corrupt(good_path, tmp_path, name)
    with pytest.raises(InputError) as err:
        PlateModel.read(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert re.search(CORRUPTIONS[name][1], message), message


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_info_on_a_corrupt_model_exits_2_with_one_line(good_path, tmp_path, name, capsys):
    path = write_corrupt(good_path, tmp_path, name)
    assert main(["info", str(path)]) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"chladni info: error: {path}: "), err
    assert re.search(CORRUPTIONS[name][1], lines[0]) and "Traceback" not in err and out == ""


def test_from_frame_refuses_metadata_that_is_not_an_object(good_path):
    frame = pd.read_parquet(good_path)
    for meta in ([1, 2], "plate", 3):
        with pytest.raises(InputError, match="x.parquet: plate model metadata must be a JSON object"):
            PlateModel.from_frame(frame, meta, source="x.parquet")


# ---------------------------------------------------------------------------------------------- valid models
def _same_after_reading(model: PlateModel, path) -> None:
    again = PlateModel.read(model.write(path))
    assert again.equals(model)
    for name in PLATE_FIELDS:
        assert again.fields[name].dtype == np.float64
    assert again.n_samples.dtype == np.int64 and again.source == str(path)


def test_valid_models_read_back_identically(tmp_path, reference0):
    _same_after_reading(small_model(), tmp_path / "small.parquet")
    _same_after_reading(reference0, tmp_path / "reference0.parquet")
    _same_after_reading(reference_plate(1, grid=21, n_notes=4), tmp_path / "reference1.parquet")
    # Nodes without data (NaN fields, n_samples 0), a note left unfitted, unknown standard errors: all valid.
    holey = small_model()
    holey.fields["dx_mm"][0, 2:4, 3:6] = np.nan
    holey.fields["std_y_mm"][0, 2:4, 3:6] = np.nan
    holey.n_samples[0, 2:4, 3:6] = 0
    for name in PLATE_FIELDS:
        holey.fields[name][2] = np.nan
    holey.n_samples[2] = 0
    holey.fields["se_dx_mm"][1, 0, 0] = np.nan
    holey.n_samples[1] = -1
    _same_after_reading(holey, tmp_path / "holey.parquet")


def test_the_real_2020_plate_reads_back_identically(tmp_path, real_model):
    _same_after_reading(real_model, tmp_path / "real.parquet")


def test_whole_floats_in_the_integer_columns_read_as_before(good_path, tmp_path):
    table = pq.read_table(good_path)
    table = _set(_set(table, "n_samples", table["n_samples"].to_numpy().astype(float)), "note",
                 table["note"].to_numpy().astype(float))
    path = tmp_path / "floats.parquet"
    pq.write_table(table, path)
    model = PlateModel.read(path)
    assert model.equals(PlateModel.read(good_path)) and model.n_samples.dtype == np.int64


# ---------------------------------------------------------------------------------------------- a model without data
@pytest.fixture()
def empty_path(tmp_path):
    return empty_model().write(tmp_path / "empty.parquet")


def test_a_model_without_data_reads_and_info_prints_it(empty_path, capsys):
    model = PlateModel.read(empty_path)
    assert not model.supported.any()
    summary = model.summary()
    assert summary["supported_fraction"] == 0.0 and np.isnan(summary["median_displacement_mm"])
    assert np.isnan(summary["per_note"][0]["max_displacement_mm"])
    assert main(["info", str(empty_path)]) == 0
    out = capsys.readouterr().out
    assert "supported nodes 0.0%" in out and "|displacement| median nan mm" in out
    assert main(["info", str(empty_path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["median_displacement_mm"] is None and data["per_note"][1]["median_noise_mm"] is None


@pytest.mark.parametrize("make", [
    lambda m: Simulator(m, seed=0),
    lambda m: PlateEnv(model=m, start=[(10.0, 10.0)], target=[TARGET]),
    lambda m: GreedyController(m, [TARGET]),
    lambda m: DPController(m, TARGET, grid=21),
    lambda m: make_controller("greedy", m, [TARGET]),
], ids=["simulator", "env", "greedy", "dp", "make_controller"])
def test_simulation_refuses_a_model_without_data(empty_path, make):
    with pytest.raises(InputError, match=f"^{re.escape(str(empty_path))}: the plate model has no node with data"):
        make(empty_path)
    with pytest.raises(InputError, match="^the plate model has no node with data"):  # in memory: no file to name
        make(empty_model())


def test_simulate_refuses_a_model_without_data(empty_path, capsys):
    assert main(["simulate", "--model", str(empty_path), "--start", "10,10", "--target", "40,30"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"chladni simulate: error: {empty_path}: the plate model has no node")


def test_import_mat_refuses_all_nan_maps_before_touching_the_output(tmp_path, good_path, capsys):
    grid = np.empty((1, 2), dtype=[("gU", "O"), ("gV", "O"), ("STD", "O")])
    for i in range(2):
        grid[0, i] = (np.full((5, 4), np.nan), np.full((5, 4), np.nan), np.full((5, 4), np.nan))
    scipy.io.savemat(tmp_path / "empty.mat", {"mapGrid": grid})
    out = tmp_path / "plate.parquet"
    out.write_bytes(good_path.read_bytes())
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["import-mat", str(tmp_path / "empty.mat"), "--out", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "error" in line]
    assert err == [f"chladni import-mat: error: {tmp_path / 'empty.mat'}: every node of all 2 maps is NaN: "
                   "no data to import"]
    assert out.read_bytes() == good_path.read_bytes() and sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_non_uniform_grid_too_fine_for_the_simulator_tables_is_refused(tmp_path, monkeypatch):
    model = small_model()
    x = model.x_mm.copy()
    x[1] = x[0] + 0.05  # the closest the reader allows on a 50 mm plate
    squeezed = PlateModel(x, model.y_mm, model.dx_mm, model.dy_mm, model.std_x_mm, model.std_y_mm,
                          n_samples=model.n_samples, notes=model.notes, plate_size_mm=model.plate_size_mm)
    path = squeezed.write(tmp_path / "squeezed.parquet")
    assert Simulator(path, noise="none").step(np.array([[[20.0, 20.0]]]), 0)[0].shape == (1, 1, 2)
    monkeypatch.setattr(simulator_module, "MAX_TABLE_BYTES", 1 << 20)
    with pytest.raises(InputError, match=rf"^{re.escape(str(path))}: the non-uniform grid \(smallest spacing 0\.05 "
                                         r"mm\) would need 801x1001 uniform nodes"):
        Simulator(path)


# ---------------------------------------------------------------------------------------------- unchecked values
def test_a_dp_lattice_without_a_target_node_names_the_lattice_that_has_one(capsys, tmp_path):
    model = small_model()  # 50 x 40 mm: lattices of 3-8 nodes have none within 1.5 mm of (20, 20), 9 has (18.75, 20)
    with pytest.raises(InputError, match=r"^the DP lattice of 3x3 nodes has no node within 1\.5 mm of the target "
                                         r"\(20, 20\) mm; the next finer lattice that has one is 9x9, and every "
                                         r"lattice of 25 or more nodes per axis has one$"):
        DPController(model, (20.0, 20.0), grid=3)
    for grid in range(4, 9):
        with pytest.raises(InputError, match="next finer lattice that has one is 9x9"):
            DPController(model, (20.0, 20.0), grid=grid)
    for grid in (9, *range(25, 40)):
        assert DPController(model, (20.0, 20.0), grid=grid)._target_nodes.any()
    path = model.write(tmp_path / "plate.parquet")
    assert main(["simulate", "--model", str(path), "--controller", "dp", "--start", "10,10", "--target", "20,20",
                 "--dp-grid", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # The command line names the option that set the lattice.
    assert len(err) == 1 and err[0].startswith("chladni simulate: error: --dp-grid 3: the DP lattice of 3x3 nodes")
    assert "next finer lattice that has one is 9x9" in err[0]
    run = tmp_path / "run"
    assert main(["train", "--model", str(path), "--start", "10,10", "--target", "20,20", "--episodes", "1",
                 "--max-plays", "5", "--eval-every", "0", "--out", str(run)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--model", str(path), "--rollouts", "1", "--dp-grid", "4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("chladni evaluate: error: --dp-grid 4: the DP lattice of 4x4 nodes")


def test_a_dp_lattice_too_large_for_memory_is_refused_before_it_is_built(capsys, tmp_path):
    model = small_model()
    with pytest.raises(InputError, match=r"^the DP lattice of 100000x100000 nodes: its transitions for \d+ notes "
                                         r"would take [\d.]+ GB \(at most 2 GB, \d+x\d+ nodes\)$"):
        DPController(model, (20.0, 20.0), grid=100_000)
    path = model.write(tmp_path / "plate.parquet")
    assert main(["simulate", "--model", str(path), "--controller", "dp", "--start", "10,10", "--target", "20,20",
                 "--dp-grid", "100000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("chladni simulate: error: the DP lattice of 100000x100000 nodes")


@pytest.mark.parametrize(("option", "value", "message"), [
    ("--particles", "100000000", "{truth}: --particles 100000000: at most 1316 balls of 0.6 mm, 1.6 diameters apart, "
                                 "fit on its 50 x 50 mm plate"),
    ("--dust", "10001", "--dust must be 0-10000, got 10001"),
])
def test_synth_recording_refuses_more_balls_or_dust_than_it_can_draw(capsys, tmp_path, option, value, message):
    truth = reference_plate(0, grid=11, n_notes=2).write(tmp_path / "truth.parquet")
    out = tmp_path / "recording"
    assert main(["synth-recording", "--truth", str(truth), "--out", str(out), option, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"chladni synth-recording: error: {message.format(truth=truth)}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["truth.parquet"]


def test_the_balls_that_fit_grow_with_the_plate_and_bound_the_library_too(tmp_path):
    from chladni_models.recordings.synthetic import SynthRecordingParameters, max_particles, synth_recording

    p = SynthRecordingParameters()
    assert max_particles((50.0, 50.0), p) == 1316 and max_particles((100.0, 100.0), p) > 4 * 1316 - 100
    assert max_particles((30.0, 30.0), p) < p.n_particles < max_particles((40.0, 40.0), p)
    truth = reference_plate(0, grid=11, n_notes=2, plate_size_mm=30.0)
    with pytest.raises(ValueError, match=r"n_particles must be 1-458 on this plate, got 600"):
        synth_recording(truth, tmp_path / "recording", p)
    assert not (tmp_path / "recording").exists()


def test_rollouts_whose_trajectories_memory_cannot_hold_are_refused_before_any_is_played(capsys, tmp_path,
                                                                                        monkeypatch):
    from chladni_models.core import episodes

    model = small_model()
    path = model.write(tmp_path / "plate.parquet")
    task = ["--model", str(path), "--start", "10,10", "--target", "20,20"]
    assert main(["simulate", *task, "--controller", "random", "--rollouts", "100000000"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "chladni simulate: error: 100000000 rollouts of up to 300 plays would keep 961.6 GB of trajectories (at most "
        "2 GB): fewer rollouts or plays"]
    assert main(["simulate", *task, "--controller", "greedy", "--rollouts", "1", "--max-plays", "100000000"]) == 2
    assert "1 rollouts of up to 100000000 plays would keep 3.2 GB" in capsys.readouterr().err
    # chladni evaluate: the baselines' rollouts are checked before the policy's (which would take hours) are played.
    assert main(["train", *task, "--episodes", "1", "--max-plays", "5", "--eval-every", "0",
                 "--out", str(tmp_path / "run")]) == 0
    capsys.readouterr()
    monkeypatch.setattr(episodes, "evaluate", lambda *a, **k: pytest.fail("the policy's rollouts were played"))
    assert main(["evaluate", str(tmp_path / "run"), "--model", str(path), "--rollouts", "100000000",
                 "--baselines", "random"]) == 2
    assert "100000000 rollouts of up to 300 plays would keep" in capsys.readouterr().err


@pytest.mark.parametrize("jobs", ["0", "100000"])
def test_track_refuses_more_workers_than_the_machine_can_run(capsys, tmp_path, jobs):
    from pipelines._common import MAX_JOBS

    # Checked before the recording is read (here there is none).
    assert main(["track", str(tmp_path / "none"), "--out", str(tmp_path / "t.parquet"), "--jobs", jobs]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"chladni track: error: --jobs: must be 1-{MAX_JOBS} (8 per core of this machine), got {jobs}"]


@pytest.mark.parametrize("grid", ["1", "302", "100000"])
def test_synth_plate_refuses_a_grid_it_cannot_build(capsys, tmp_path, grid):
    assert main(["synth-plate", "--grid", grid, "--out", str(tmp_path / "plate.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"chladni synth-plate: error: --grid must be 2-301, got {grid} (a plate of 301x301 nodes takes "
                   f"about 2 GB to build)"]
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("command", ["assemble", "control", "evaluate", "report", "simulate", "synth-plate",
                                     "synth-recording", "train"])
@pytest.mark.parametrize("value", ["-1", "4294967296", "1.5", "x"])
def test_every_seed_option_refuses_what_no_generator_takes(capsys, command, value):
    # Refused by argparse (whose errors exit from the parser), before the command's other (here missing)
    # arguments are looked at.
    with pytest.raises(SystemExit) as info:
        main([command, "--seed", value])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    refusal = "must be 0 to 4294967295 (2^32 - 1)" if value in ("-1", "4294967296") else "not a whole number"
    assert len(err) == 1 and f"argument --seed: {refusal}" in err[0], err


@pytest.mark.parametrize(("start", "message"), [
    ([(80.0, 80.0)], r"options\['start'\]: start positions must lie on the 50x40 mm plate"),
    ([(10.0, 40.5)], r"options\['start'\]: start positions must lie on the 50x40 mm plate"),
    ([(-0.1, 5.0)], r"options\['start'\]: start positions must lie on the 50x40 mm plate"),
    ([(np.nan, 5.0)], r"options\['start'\] must be finite"),
    ([(10.0, 10.0), (20.0, 20.0)], r"options\['start'\] needs 1 positions"),
])
def test_reset_refuses_a_start_the_constructor_refuses(start, message):
    env = PlateEnv(model=small_model(), start=[(10.0, 10.0)], target=[TARGET])
    with pytest.raises(ValueError, match=message):
        env.reset(seed=0, options={"start": start})
    with pytest.raises(ValueError):
        PlateEnv(model=small_model(), start=start, target=[TARGET])
    _, info = env.reset(seed=0, options={"start": [(50.0, 40.0)]})  # the far corner is on the plate
    np.testing.assert_array_equal(info["positions_mm"], [[50.0, 40.0]])


@pytest.fixture()
def pair_recording(tmp_path):
    """One before/after image pair (one play of C6), and tracks of one ball moving 0.5 mm right."""
    folder = tmp_path / "pairs"
    folder.mkdir()
    for side in ("in", "out"):
        image = folder / pair_filename("r", 0, 1046.5, 500, 0.5, side, ".png")
        cv2.imwrite(str(image), np.full((256, 256), 80, np.uint8))
    tracks = pd.DataFrame({"frame": [0, 1, 0, 1], "particle": [0, 0, 1, 1], "x_px": [50.0, 52.5, 90.0, 90.0],
                           "y_px": [100.0, 100.0, 60.0, 60.0], "x_mm": [10.0, 10.5, 18.0, 18.0],
                           "y_mm": [20.0, 20.0, 12.0, 12.0]})
    return folder, tracks


def test_tracks_with_nan_positions_name_the_file_the_column_and_the_row(pair_recording, tmp_path):
    folder, tracks = pair_recording
    samples, _ = extract_samples(tracks, folder)
    np.testing.assert_allclose(samples["dx_mm"], [0.5, 0.0])
    source = tmp_path / "tracks.parquet"
    for column, value, shown in (("y_mm", np.nan, "nan"), ("x_px", np.inf, "inf"), ("x_mm", "left", "'left'")):
        bad = tracks.astype({column: object}) if isinstance(value, str) else tracks.copy()
        bad.loc[[1, 3], column] = value
        with pytest.raises(InputError) as err:
            extract_samples(bad, folder, tracks_source=source)
        assert str(err.value) == (f"{source}: tracks column {column} holds {shown} at row 1 (frame 1, particle 0) and "
                                  "1 other row(s): positions must be finite numbers, not NaN or infinite")


NOTES = chromatic_notes()


@pytest.mark.parametrize(("value", "index"), [
    ("C6", 0), ("c6", 0), ("D8", 26), ("d8", 26), ("C#7", 13), ("c#7", 13), ("D#10", 51), (" A8 ", 33),
    (0, 0), (51, 51), ("3", 3), (" 17 ", 17), (np.int64(5), 5), ("4.0", 4),
])
def test_parse_note_takes_a_name_or_an_index(value, index):
    assert parse_note(value, NOTES) == index
    assert resolve_notes([value], NOTES).tolist() == [index]


@pytest.mark.parametrize("value, hint", [("H7", ""), ("D11", "D10"), ("C5", ""), ("52", ""), ("-1", ""),
                                         ("2.5", ""), ("", ""), ("nan", ""), ("inf", ""), ("C#", "C#9"),
                                         (True, ""), ("A77", "A7")])
def test_parse_note_refuses_anything_else_in_one_line_with_the_valid_names_and_range(value, hint):
    with pytest.raises(InputError) as err:
        parse_note(value, NOTES, source="plays.csv")
    message = str(err.value)
    hint = f"did you mean {hint}? " if hint else ""
    assert message == (f"plays.csv: unknown note {str(value).strip()!r} ({hint}expected a name: C6, C#6, ..., D#10, "
                       "case-insensitive, flats as Db8; or a whole index 0-51)")
    with pytest.raises(InputError, match=r"^unknown note 'G6' \(expected a name: C6, C#6, D6, case-insensitive, "
                                         r"flats as Db8; or a whole index 0-2\)$"):
        parse_note("G6", chromatic_notes(3))


@pytest.mark.parametrize("flat, sharp", [("Db8", "C#8"), ("eb7", "D#7"), ("Bb6", "A#6"), ("Cb7", "B6"),
                                         ("Fb7", "E7"), ("G\u266d9", "F#9")])
def test_a_flat_is_the_sharp_of_the_note_below(flat, sharp):
    assert parse_note(flat, NOTES) == parse_note(sharp, NOTES)


def test_every_name_info_lists_is_accepted(good_path, capsys):
    assert main(["info", str(good_path), "--json"]) == 0
    listed = [(p["note"], p["name"]) for p in json.loads(capsys.readouterr().out)["per_note"]]
    notes = PlateModel.read(good_path).notes
    assert listed == [(0, "C6"), (1, "C#6"), (2, "D6")]
    assert all(parse_note(name, notes) == index and parse_note(name.lower(), notes) == index for index, name in listed)


@pytest.mark.parametrize("column, value", [("frame", np.nan), ("frame", 1.5), ("particle", -1)])
def test_tracks_whose_frame_or_particle_is_not_a_whole_number_are_refused(pair_recording, tmp_path, column, value):
    folder, tracks = pair_recording
    bad = tracks.astype({column: float})
    bad.loc[2, column] = value
    source = tmp_path / "tracks.parquet"
    with pytest.raises(InputError) as err:
        extract_samples(bad, folder, tracks_source=source)
    assert str(err.value) == (f"{source}: tracks column {column} holds {float(value):g} at row 2: frames and "
                              "particles must be whole numbers of 0 or more")


def test_samples_of_tracks_with_a_nan_frame_keep_an_existing_output(pair_recording, tmp_path, capsys):
    folder, tracks = pair_recording
    bad = tracks.astype({"frame": float})
    bad.loc[0, "frame"] = np.nan
    path = tmp_path / "tracks.parquet"
    from chladni_models.core.fileio import write_parquet_table
    from chladni_models.core.tables import TRACKS, table_metadata

    write_parquet_table(bad, path, table_metadata(TRACKS))
    out = tmp_path / "samples.parquet"
    out.write_bytes(b"the samples of before")
    assert main(["samples", str(path), "--recording", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tracks column frame holds nan at row 0" in err[0], err
    assert out.read_bytes() == b"the samples of before"
