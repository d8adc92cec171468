"""`chladni export`: a plate model as the lab's MATLAB maps (back through import-mat unchanged), trajectories,
learning logs and evaluations as CSV, and the format from the output's suffix; bad requests refused first."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from chladni_models import PlateModel
from chladni_models.runs.evaluation import read_evaluation
from pipelines.cli import main


@pytest.fixture(scope="module")
def plate(tmp_path_factory):
    from chladni_models.plates.reference import reference_plate

    path = tmp_path_factory.mktemp("plate") / "ref.parquet"
    reference_plate(0, grid=21, n_notes=12).write(path)
    return path


@pytest.fixture(scope="module")
def trajectories(plate, tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "trajectories.parquet"
    assert main(["simulate", "--model", str(plate), "--controller", "greedy", "--start", "10,10;30,30",
                 "--target", "15,15;35,20", "--rollouts", "3", "--max-plays", "25", "--out", str(path)]) == 0
    return path


def test_export_mat_then_import_mat_gives_the_model_back(plate, tmp_path, capsys):
    mat, back = tmp_path / "maps.mat", tmp_path / "back.parquet"
    assert main(["export", str(plate), "--out", str(mat)]) == 0
    out = capsys.readouterr().out
    assert "12 maps on a 21x21 grid" in out and f"chladni import-mat {mat} --plate-size-mm 50" in out
    assert main(["import-mat", str(mat), "--plate-size-mm", "50", "--out", str(back)]) == 0
    model, again = PlateModel.read(plate), PlateModel.read(back)
    np.testing.assert_array_max_ulp(again.dx_mm, model.dx_mm, maxulp=1)
    np.testing.assert_array_max_ulp(again.dy_mm, model.dy_mm, maxulp=1)
    np.testing.assert_allclose(again.std_x_mm, model.std_x_mm, rtol=1e-14)
    assert list(again.notes["name"]) == list(model.notes["name"])
    # The imported model exports to the same maps: from here on the round trip is exact.
    assert main(["export", str(back), "--format", "mat", "--out", str(tmp_path / "again.mat")]) == 0
    assert main(["import-mat", str(tmp_path / "again.mat"), "--out", str(tmp_path / "again.parquet")]) == 0
    third = PlateModel.read(tmp_path / "again.parquet")
    for name in ("dx_mm", "dy_mm", "std_x_mm", "std_y_mm"):
        np.testing.assert_array_equal(third.fields[name], again.fields[name])


def test_export_trajectories_as_csv_keeps_every_row_and_column(trajectories, tmp_path, capsys):
    out = tmp_path / "trajectories.csv"
    assert main(["export", str(trajectories), "--out", str(out)]) == 0
    frame = pd.read_parquet(trajectories)
    assert f"{len(frame)} rows (trajectories" in capsys.readouterr().out
    csv = pd.read_csv(out)
    assert list(csv.columns) == list(frame.columns)
    pd.testing.assert_frame_equal(csv, frame.reset_index(drop=True), check_dtype=False, rtol=1e-12)
    assert set(csv["particle"]) == {0, 1} and csv["reward"].isna().sum() == 3 * 2  # rollouts x particles: the last rows


def test_export_evaluation_as_csv_one_row_per_controller(plate, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--model", str(plate), "--start", "10,10", "--target", "15,15", "--episodes", "2",
                 "--max-plays", "20", "--eval-every", "1", "--eval-rollouts", "2", "--eval-max-plays", "20",
                 "--out", str(run)]) == 0
    evaluation = tmp_path / "evaluation.json"
    assert main(["evaluate", str(run), "--model", str(plate), "--rollouts", "4", "--max-plays", "40",
                 "--dp-grid", "31", "--out", str(evaluation)]) == 0
    capsys.readouterr()
    out = tmp_path / "evaluation.csv"
    assert main(["export", str(evaluation), "--format", "csv", "--out", str(out)]) == 0
    assert "4 rows (evaluation" in capsys.readouterr().out
    csv = pd.read_csv(out)
    doc = read_evaluation(evaluation)
    assert list(csv["controller"]) == ["policy", "random", "greedy", "dp"]
    rows = {"policy": doc, **doc["baselines"]}
    for _, row in csv.iterrows():
        summary = rows[row["controller"]]
        for key in ("rollouts", "success_rate", "median_plays", "plays_q25", "return_60", "max_plays"):
            expected = summary[key]
            assert (math.isnan(row[key]) and math.isnan(expected)) or row[key] == pytest.approx(expected), key
        assert [row["success_ci95_low"], row["success_ci95_high"]] == pytest.approx(summary["success_rate_ci95"])
    dp = doc["baselines"]["dp"]["median_plays"]
    assert csv.loc[0, "median_plays_over_dp"] == pytest.approx(doc["median_plays"] / dp)
    assert json.loads(evaluation.read_text())["baselines"]  # the source is left as it was


def test_export_a_learning_log_as_csv(plate, tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--model", str(plate), "--start", "10,10", "--target", "15,15", "--episodes", "3",
                 "--max-plays", "10", "--eval-every", "1", "--eval-rollouts", "1", "--eval-max-plays", "10",
                 "--out", str(run)]) == 0
    assert main(["export", str(run / "learning_log.parquet"), "--out", str(tmp_path / "log.csv")]) == 0
    assert list(pd.read_csv(tmp_path / "log.csv")["episode"]) == [1, 2, 3]


@pytest.mark.parametrize("args, message", [
    (["{plate}", "--out", "{d}/maps.txt"], "maps.txt: give --format mat or csv, or an output name ending in .mat"),
    (["{plate}", "--format", "csv", "--out", "{d}/maps.mat"], "maps.mat: --format csv does not write a .mat file"),
    (["{plate}", "--out", "{d}"], "is a folder; give a file name"),
    (["{traj}", "--out", "{d}/maps.mat"], "is a trajectories table, expected a plate model"),
    (["{d}/absent.parquet", "--out", "{d}/x.csv"], "absent.parquet: no such file"),
    (["{d}/evaluation.json", "--out", "{d}/x.mat"], "evaluation.json: is JSON (an evaluation?)"),
    (["{d}/evaluation.json", "--out", "{d}/x.csv"], "evaluation.json: not an evaluation of chladni evaluate"),
    (["{d}/damaged.parquet", "--out", "{d}/x.csv"], "damaged.parquet: declares the column(s) reward of a "
                                                     "trajectories table but lacks them"),
])
def test_bad_requests_are_refused_with_one_line_and_nothing_written(plate, trajectories, tmp_path, capsys, args,
                                                                     message):
    (tmp_path / "evaluation.json").write_text(json.dumps({"what": "not an evaluation"}))
    # A trajectories table that lost a column and kept the metadata that declares it.
    import pyarrow.parquet as pq

    pq.write_table(pq.read_table(trajectories).drop(["reward"]), tmp_path / "damaged.parquet")
    before = sorted(p.name for p in tmp_path.iterdir())
    words = [a.format(plate=plate, traj=trajectories, d=tmp_path) for a in args]
    assert main(["export", *words]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
