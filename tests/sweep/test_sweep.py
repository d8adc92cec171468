"""`chladni sweep` on the local cluster: a cell is exactly `chladni train` + `chladni evaluate`, finished cells are
skipped, failed cells are recorded while the others go on, an interrupted sweep continues, and the sweep file is
checked with one-line errors naming the file and the key (hostile input). The run on a real scheduler with a
worker killed midway is tests/sweep/test_sweep_cluster.py."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from chladni_models.core.errors import InputError
from pipelines.cli import main

BASE = """
name = "tiny"
algorithms = ["nfq"]
episodes = [2]
seeds = [0, 1]

[plates]
ref = { model = "plate.parquet" }

[tasks.one]
start = [[10, 10]]
target = [[20, 10]]

[training]
max_plays = 20
eval_every = 1
eval_rollouts = 2
eval_max_plays = 20
checkpoint_every = 1

[evaluation]
rollouts = 3
max_plays = 40
baselines = ["random", "greedy"]
seed = 3
"""


@pytest.fixture
def folder(tmp_path, reference0):
    reference0.write(tmp_path / "plate.parquet")
    return tmp_path


def _sweep(folder: Path, text: str = BASE, name: str = "sweep.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_a_cell_is_train_plus_evaluate_and_a_rerun_skips_finished_cells(folder, capsys):
    sweep = _sweep(folder)
    out = folder / "out"
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "2"]) == 0
    assert "2 cells (0 finished before, 2 run now, on 2 worker(s)" in capsys.readouterr().out
    table = pd.read_parquet(out / "results.parquet")
    assert list(table["cell"]) == ["ref_one_nfq_default_e2_s0", "ref_one_nfq_default_e2_s1"]
    assert (table["status"] == "ok").all() and (table["attempts"] == 1).all()
    # The same run by the two commands, by hand.
    assert main(["train", "--model", str(folder / "plate.parquet"), "--start", "10,10", "--target", "20,10",
                 "--episodes", "2", "--max-plays", "20", "--eval-every", "1", "--eval-rollouts", "2",
                 "--eval-max-plays", "20", "--seed", "1", "--out", str(folder / "run")]) == 0
    assert main(["evaluate", str(folder / "run"), "--model", str(folder / "plate.parquet"), "--rollouts", "3",
                 "--max-plays", "40", "--baselines", "random,greedy", "--seed", "3",
                 "--out", str(folder / "evaluation.json")]) == 0
    capsys.readouterr()
    cell = out / "cells" / "ref_one_nfq_default_e2_s1"
    for name in ("policy.pt", "q_snapshots.pt"):
        assert (cell / "run" / name).read_bytes() == (folder / "run" / name).read_bytes()
    assert (cell / "evaluation.json").read_bytes() == (folder / "evaluation.json").read_bytes()
    pd.testing.assert_frame_equal(pd.read_parquet(cell / "run" / "learning_log.parquet"),
                                  pd.read_parquet(folder / "run" / "learning_log.parquet"), check_exact=True)
    doc = json.loads((folder / "evaluation.json").read_text())
    row = table.iloc[1]
    assert row["success_rate"] == doc["success_rate"] and row["median_plays"] == pytest.approx(doc["median_plays"],
                                                                                               nan_ok=True)
    assert [row["success_low"], row["success_high"]] == doc["success_rate_ci95"]
    assert row["greedy_success_rate"] == doc["baselines"]["greedy"]["success_rate"]
    assert list(row["curve_episodes"]) == [1, 2] and row["train_s"] > 0
    page = (out / "index.html").read_text()
    assert "95 % CI" in page and "data:image/png;base64," in page and "ref_one_nfq_default_e2_s1" in page
    # Run again: nothing is trained or evaluated again, nothing changes but the table's timestamp.
    cells = _tree(out / "cells")
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    assert "(2 finished before, 0 run now, nothing to run; 0 failed)" in capsys.readouterr().out
    assert _tree(out / "cells") == cells
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), table)
    # A second sweep on a folder in use is refused up front, and leaves the first's folder as it is.
    import fcntl
    import os

    before = _tree(out)
    held = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the sweep running on it holds it
        assert main(["sweep", str(sweep), "--out", str(out)]) == 2
    finally:
        os.close(held)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"chladni sweep: error: {out}: is in use by another sweep running on it: wait for that one to "
                   "end, or give another --out"]
    assert _tree(out) == before


def test_a_failed_cell_is_recorded_the_others_go_on_and_a_rerun_retries_it(folder, capsys):
    sweep = _sweep(folder)
    out = folder / "out"
    blocked = out / "cells" / "ref_one_nfq_default_e2_s0" / "run.partial"
    blocked.parent.mkdir(parents=True)
    blocked.write_text("in the way")
    (out / "sweep.json").write_text(json.dumps({"format": "chladni-sweep", "version": 1}))
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1"]) == 1
    captured = capsys.readouterr()
    assert f"ref_one_nfq_default_e2_s0: failed: {blocked}: is a file, not an interrupted run" in captured.err
    assert "1 failed" in captured.out
    table = pd.read_parquet(out / "results.parquet")
    assert list(table["status"]) == ["failed", "ok"]
    assert table["error"].iloc[0] == f"{blocked}: is a file, not an interrupted run" and table["error"].iloc[1] == ""
    assert "failed" in (out / "index.html").read_text()
    blocked.unlink()
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1"]) == 0
    assert "(1 finished before, 1 run now" in capsys.readouterr().out
    assert list(pd.read_parquet(out / "results.parquet")["status"]) == ["ok", "ok"]


def test_an_interrupted_sweep_keeps_its_finished_cells_and_continues(folder, capsys, monkeypatch):
    import chladni_models.sweep.engine as engine

    sweep = _sweep(folder)
    out = folder / "out"
    original = engine._write_table
    calls = []

    def interrupted(*args, **kwargs):
        calls.append(1)
        original(*args, **kwargs)
        if len(calls) == 2:           # the first cell is in the table: Ctrl-C now
            raise KeyboardInterrupt

    monkeypatch.setattr(engine, "_write_table", interrupted)
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1"]) == 130
    assert len(pd.read_parquet(out / "results.parquet")) == 1
    # The cell that was running may have finished meanwhile (its worker writes its row): then it is kept too.
    done = sum(json.loads(p.read_text())["status"] == "ok" for p in (out / "cells").glob("*/cell.json"))
    assert done in (1, 2)
    monkeypatch.setattr(engine, "_write_table", original)
    capsys.readouterr()
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1"]) == 0
    assert f"({done} finished before, {2 - done} run now" in capsys.readouterr().out
    table = pd.read_parquet(out / "results.parquet")
    assert (table["status"] == "ok").all() and len(table) == 2


# ---------------------------------------------------------------------------------------------- hostile input
@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t + "\nbogus = 1\n", "bogus: unknown key"),
    (lambda t: t.replace("seeds = [0, 1]", "seeds = [0, 0]"), "seeds[1]: 0 is given twice"),
    (lambda t: t.replace("seeds = [0, 1]", "seeds = [-1]"), "seeds[0]: must be at least 0, got -1"),
    (lambda t: t.replace("seeds = [0, 1]", "seeds = []"), "seeds: must not be empty"),
    (lambda t: t.replace("seeds = [0, 1]", "seeds = [4294967296]"), "seeds[0]: must be at most 4294967295, got"),
    (lambda t: t.replace("seeds = [0, 1]", ""), "seeds: missing"),
    (lambda t: t.replace("episodes = [2]", 'episodes = ["2"]'), "episodes[0]: must be a whole number, got a string"),
    (lambda t: t.replace("episodes = [2]", "episodes = [0]"), "episodes[0]: must be at least 1, got 0"),
    (lambda t: t.replace('"nfq"]', '"nfq-rbf"]'), "algorithms[0]: unknown algorithm 'nfq-rbf'; choose from"),
    (lambda t: t.replace('ref = { model = "plate.parquet" }', 'ref = { model = "missing.parquet" }'),
     "plates.ref.model: no such file"),
    (lambda t: t.replace('ref = { model = "plate.parquet" }', 'ref = { reference = 0, model = "plate.parquet" }'),
     "plates.ref: needs exactly one of model"),
    (lambda t: t.replace('ref = { model = "plate.parquet" }', 'ref = { reference = 0, colour = 1 }'),
     "plates.ref.colour: unknown key"),
    (lambda t: t.replace('ref = { model', '"my plate" = { model'), "plates: names become folder names"),
    (lambda t: t.replace("target = [[20, 10]]", "target = [[20, 10], [30, 30]]"),
     "tasks.one.target: has 2 positions but start has 1"),
    (lambda t: t.replace("start = [[10, 10]]", "start = [[10, 10, 3]]"), "tasks.one.start[0]: must be [x, y] in mm"),
    (lambda t: t.replace("start = [[10, 10]]", 'start = "10,10"'), "tasks.one.start: must be a list of [x, y]"),
    (lambda t: t.replace("target = [[20, 10]]", "target = [[20, 10]]\nparticles = 2"),
     "tasks.one.particles: is 2 but start has 1 positions"),
    (lambda t: t.replace("target = [[20, 10]]", "target = [[20, 10]]\ntolerance_mm = -1"),
     "tasks.one.tolerance_mm: must be a positive number, got -1"),
    (lambda t: t.replace("target = [[20, 10]]", "target = [[20, 10]]\ngoal = 1"), "tasks.one.goal: unknown key"),
    (lambda t: t + "\n[settings]\nridge = { gamma = 0.9 }\n", "settings.ridge: unknown nfq setting(s): gamma"),
    (lambda t: t + "\n[settings]\nridge = { rbf_ridge = -1 }\n", "settings.ridge: rbf_ridge must be > 0, got -1"),
    (lambda t: t.replace("max_plays = 20\neval_every", "max_plays = 0\neval_every"),
     "training.max_plays: must be at least 1, got 0"),
    (lambda t: t.replace("eval_every = 1", "eval_every = 1\nstart_mode = 'anywhere'"),
     "training.start_mode: must be one of"),
    (lambda t: t.replace('baselines = ["random", "greedy"]', 'baselines = ["oracle"]'),
     "evaluation.baselines[0]: unknown controller 'oracle'"),
    (lambda t: t.replace("rollouts = 3", "rollout = 3"), "evaluation.rollout: unknown key"),
    (lambda t: t.replace("eval_rollouts = 2", "eval_rollouts = 100001"),
     "training.eval_rollouts: must be at most 100000, got 100001"),
    (lambda t: t.replace("target = [[20, 10]]", "target = [[90, 10]]"),
     "tasks.one.target positions must lie on the 50x50 mm plate of plates.ref"),
    # Plates "ref" and "ref_one" with tasks "one" and "one_one" both make ref_one_one_...: refused, not merged.
    (lambda t: t.replace('ref = { model = "plate.parquet" }', 'ref = { model = "plate.parquet" }\n'
                         'ref_one = { model = "plate.parquet" }')
     + "\n[tasks.one_one]\nstart = [[10, 10]]\ntarget = [[30, 10]]\n",
     "two cells would share the folder ref_one_one_nfq_default_e2_s0: plate 'ref', task 'one_one', setting "
     "'default' and plate 'ref_one', task 'one', setting 'default'"),
    (lambda t: t.replace("[tasks.one]", "[tasks.one"), "not valid TOML (Expected ']' at the end of a table "
                                                       "declaration (at line 10, column 11))"),
])
def test_a_bad_sweep_file_is_one_line_naming_the_file_and_the_key(folder, capsys, edit, message):
    sweep = _sweep(folder, edit(BASE))
    out = folder / "out"
    assert main(["sweep", str(sweep), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"chladni sweep: error: {sweep}: "), err
    assert message in err


def test_bad_files_and_options_are_refused_before_anything_runs(folder, capsys):
    sweep = _sweep(folder)
    cases = [
        (["sweep", str(folder / "none.toml"), "--out", str(folder / "o")], f"{folder / 'none.toml'}: no such file"),
        (["sweep", str(folder), "--out", str(folder / "o")], "is a folder, expected a sweep file"),
        (["sweep", str(folder / "plate.parquet"), "--out", str(folder / "o")], "not a text file"),
        (["sweep", str(sweep), "--out", str(folder / "plate.parquet")], "plate.parquet: is a file; give a folder"),
        (["sweep", str(sweep), "--out", str(folder / "o"), "--workers", "0"], "--workers: must be 1-"),
        (["sweep", str(sweep), "--out", str(folder / "o"), "--workers", "100000"], "--workers: must be 1-"),
        (["sweep", str(sweep), "--out", str(folder / "o"), "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
         "--workers sizes the local cluster"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, (args, err)
    assert not (folder / "o").exists()
    other = folder / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main(["sweep", str(sweep), "--out", str(other)]) == 2
    assert "is not the output of chladni sweep (no sweep.json)" in capsys.readouterr().err
    assert _tree(other) == {"notes.txt": b"mine"}


def test_an_output_folder_keeps_its_table_byte_for_byte_when_the_sweep_fails_and_refuses_changed_cells(folder, capsys):
    sweep = _sweep(folder)
    out = folder / "out"
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1"]) == 0
    before = _tree(out)
    _sweep(folder, BASE.replace("[tasks.one", "[tasks.one\n"))
    assert main(["sweep", str(sweep), "--out", str(out)]) == 2
    assert _tree(out) == before
    # The same cell names with another tolerance: refused, naming the cell's parameters.
    _sweep(folder, BASE.replace("target = [[20, 10]]", "target = [[20, 10]]\ntolerance_mm = 2"))
    capsys.readouterr()
    assert main(["sweep", str(sweep), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "parameters.json: cell ref_one_nfq_default_e2_s0 was run with other parameters" in err
    assert _tree(out) == before


def test_an_unreachable_scheduler_is_one_line(folder):
    from chladni_models.sweep import read_sweep, run_sweep

    with pytest.raises(InputError, match=r"--scheduler tcp://127.0.0.1:9: cannot connect"):
        run_sweep(read_sweep(_sweep(folder)), folder / "out", scheduler="tcp://127.0.0.1:9", connect_timeout_s=1)


_ALLOCATIONS = """
import ctypes, sys
import numpy as np

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "restore":
    from chladni_models.core.cluster import restore_allocator
    assert restore_allocator()
for _ in range(3):
    before = libc.mallinfo2().hblkhd  # bytes in chunks mapped on their own (not in the arena)
    a = np.ones(2**20)  # 8 MB, made and freed: what a learner's refit does with its arrays
    mapped = libc.mallinfo2().hblkhd - before
    del a
print(mapped)
"""


def _glibc_with_mallinfo2() -> bool:
    import ctypes

    try:
        return hasattr(ctypes.CDLL("libc.so.6"), "mallinfo2")
    except OSError:
        return False


@pytest.mark.skipif(not _glibc_with_mallinfo2(), reason="glibc's allocator only (mallinfo2: glibc 2.33 or later)")
def test_workers_get_the_allocator_of_a_plain_process_back():
    """Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536, which freezes glibc's mmap threshold at 128 kB: every
    large array is then mapped anew (its pages faulted in each time). restore_allocator, run by the workers'
    plugin, puts such arrays back in the arena, as a plain process does once it has freed one."""
    import os
    import subprocess
    import sys

    base = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}

    def mapped_bytes(mode: str, **extra: str) -> int:
        out = subprocess.run([sys.executable, "-c", _ALLOCATIONS, mode], env={**base, **extra},
                             capture_output=True, text=True, check=True)
        return int(out.stdout)

    frozen = {"MALLOC_TRIM_THRESHOLD_": "65536"}  # what the nanny sets for its workers
    assert mapped_bytes("keep", **frozen) >= 8 * 2**20  # the third array, too, mapped on its own
    assert mapped_bytes("restore", **frozen) == 0
    assert mapped_bytes("keep") == 0  # a plain process, for reference


def _worker_environment(_: int) -> dict:
    import os

    return {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}


def test_a_local_cluster_leaves_the_callers_environment_alone():
    """Dask's nannies write their pre-spawn environment into the calling process; the engine puts it back, and
    its workers start without the allocator setting that makes large arrays slow, one BLAS thread each."""
    import os

    import chladni_models  # noqa: F401  (its imports set variables of their own before the snapshot)
    from chladni_models.sweep import dask_client

    before = dict(os.environ)
    with dask_client(workers=1) as client:
        seen = client.submit(_worker_environment, 0).result()
        assert dict(os.environ) == before
    assert dict(os.environ) == before
    assert seen == {"MALLOC_TRIM_THRESHOLD_": None, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def test_a_scheduler_that_accepts_and_never_answers_is_one_line_within_the_timeout(folder):
    import socket
    import time

    from chladni_models.sweep import read_sweep, run_sweep

    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen(8)  # the kernel accepts connections; nothing ever reads or answers them
    port = mute.getsockname()[1]
    t0 = time.perf_counter()
    try:
        with pytest.raises(InputError, match=rf"--scheduler tcp://127.0.0.1:{port}: accepted the connection but "
                                             r"did not answer within 6 s"):
            run_sweep(read_sweep(_sweep(folder)), folder / "out", scheduler=f"tcp://127.0.0.1:{port}",
                      connect_timeout_s=1)
    finally:
        mute.close()
    assert time.perf_counter() - t0 < 20
    assert not (folder / "out").exists()
