"""`chladni train --rig`: the same learner and run folder as in simulation, learning on a (virtual) rig whose every
play is recorded as a session."""

from __future__ import annotations

import csv
import json

import pytest
from test_rig_support import rig_doc

from pipelines.cli import main

#: The suite's virtual rig, small and in the clean look (fast to track).
RIG = rig_doc(**{"camera.look": "clean", "camera.seed": 0, "settle_ms": 1})


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    from chladni_models.plates.reference import reference_plate

    d = tmp_path_factory.mktemp("rig")
    reference_plate(0).write(d / "plate.parquet")
    (d / "rig.json").write_text(json.dumps(RIG))
    return d


def _train(d, out, session, *extra):
    return main(["train", "--rig", str(d / "rig.json"), "--model", str(d / "plate.parquet"), "--start", "10,10",
                 "--target", "20,10", "--episodes", "2", "--max-plays", "15", "--eval-every", "0", "--seed", "3",
                 "--out", str(out), "--session", str(session), "-q", *extra])


def test_train_on_a_virtual_rig_records_every_play(rig_files, tmp_path, capsys):
    assert _train(rig_files, tmp_path / "run", tmp_path / "session") == 0
    assert (tmp_path / "run" / "policy.json").is_file()
    with open(tmp_path / "session" / "plays.csv") as f:
        rows = list(csv.DictReader(f))
    # Every training play is in the session, and only those (no evaluation on the rig: --eval-every 0): the
    # learning log counts them.
    import pandas as pd

    log = pd.read_parquet(tmp_path / "run" / "learning_log.parquet")
    assert len(rows) == int(log["plays"].sum()) and 2 <= len(rows) <= 30
    # The session is a recording: fit-video refits the plate from it.
    assert main(["fit-video", str(tmp_path / "session"), "--grid", "6", "--min-samples", "1", "--out",
                 str(tmp_path / "refit.parquet"), "-q"]) == 0


def test_the_same_seed_gives_the_same_run_on_the_rig(rig_files, tmp_path):
    for name in ("a", "b"):
        assert _train(rig_files, tmp_path / name, tmp_path / f"session-{name}") == 0
    import pandas as pd

    a, b = (pd.read_parquet(tmp_path / n / "learning_log.parquet") for n in "ab")
    pd.testing.assert_frame_equal(a, b)


def test_rig_options_are_checked_before_any_work(rig_files, tmp_path, capsys):
    (tmp_path / "taken").mkdir()
    assert _train(rig_files, tmp_path / "run", tmp_path / "taken") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "taken: exists; a session is recorded into a new folder" in err[0], err
    assert not (tmp_path / "run").exists() and not (tmp_path / "run.partial").exists()
    assert main(["train", "--model", str(rig_files / "plate.parquet"), "--start", "10,10", "--target", "20,10",
                 "--session", str(tmp_path / "s"), "--out", str(tmp_path / "run")]) == 2
    assert "--session is for a run on a rig" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{")
    assert main(["train", "--rig", str(tmp_path / "bad.json"), "--model", str(rig_files / "plate.parquet"),
                 "--start", "10,10", "--target", "20,10", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0], err
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob("rig-sessions*"))
