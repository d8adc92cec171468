"""The acceptance test of `chladni sweep` beyond one process: a real `dask scheduler` and two `dask worker`
processes on 127.0.0.1, a small sweep submitted to them, one worker killed (SIGKILL) in the middle of a cell,
and the same table, number for number per cell, as the same sweep on the local cluster: seeds decide, not the
worker. Everything started here dies with the test (a finaliser kills it; the kernel kills it if this process
dies first)."""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from chladni_models.sweep import RESULTS_COLUMNS
from pipelines.cli import main

#: Columns that are numbers of the cell (the others are timings, the worker and how many attempts it took).
NUMBERS = [c for c in RESULTS_COLUMNS if c not in ("train_s", "evaluate_s", "cell_s", "cpu_s", "queued_s",
                                                   "started_unix", "finished_unix", "received_unix", "worker",
                                                   "attempts")]

SWEEP = """
name = "acceptance"
algorithms = ["nfq"]
episodes = [{episodes}]
seeds = [0, 1, 2]

[plates]
ref = {{ model = "plate.parquet" }}

[tasks.one]
start = [[10, 10]]
target = [[22, 10]]

[training]
max_plays = 25
eval_every = 4
eval_rollouts = 2
eval_max_plays = 25
checkpoint_every = 2

[evaluation]
rollouts = 4
max_plays = 40
baselines = ["greedy"]
"""


def _die_with_me() -> None:
    """In the child: SIGKILL when the test process dies (Linux), so nothing outlives a killed pytest."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG


@pytest.fixture
def processes():
    """Start processes that are all killed when the test ends, passed or failed."""
    started: list[subprocess.Popen] = []

    def start(args: list[str], **kwargs) -> subprocess.Popen:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(args, env=env, preexec_fn=_die_with_me, stdout=subprocess.DEVNULL,
                                stderr=kwargs.pop("stderr", subprocess.DEVNULL), **kwargs)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
    for proc in started:
        proc.wait(timeout=30)


#: The `dask` command of this virtualenv.
DASK = str(Path(sys.executable).with_name("dask"))


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _attempts(out: Path) -> dict[str, list[dict]]:
    found = {}
    for folder in sorted((out / "cells").glob("*/attempts")):
        found[folder.parent.name] = [json.loads(p.read_text()) for p in sorted(folder.iterdir())
                                     if p.suffix == ".json" and p.stat().st_size]
    return found


def _numbers(table: Path) -> pd.DataFrame:
    return pd.read_parquet(table)[NUMBERS].sort_values("cell").reset_index(drop=True)


def _cluster_sweep(tmp_path: Path, reference0, processes, episodes: int, kill: bool) -> tuple[Path, Path]:
    """The sweep run by a real scheduler and two workers (one killed in a cell when ``kill``); returns the sweep
    file and the output folder."""
    reference0.write(tmp_path / "plate.parquet")
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP.format(episodes=episodes))
    scheduler_file = tmp_path / "scheduler.json"
    processes([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
               "--scheduler-file", str(scheduler_file)])
    _wait(lambda: scheduler_file.is_file() and scheduler_file.stat().st_size > 0, 60, "the scheduler")
    address = json.loads(scheduler_file.read_text())["address"]
    workers = [processes([DASK, "worker", address, "--nthreads", "1", "--no-nanny", "--host", "127.0.0.1",
                          "--no-dashboard", "--name", f"w{i}"], cwd=str(Path(__file__).resolve().parents[2]))
               for i in range(2)]
    out = tmp_path / "cluster"
    driver = processes([sys.executable, "-m", "pipelines", "sweep", str(sweep), "--out", str(out), "--scheduler",
                        address], cwd=str(Path(__file__).resolve().parents[2]), stderr=subprocess.PIPE)
    if kill:
        victim = workers[0]

        def in_a_cell() -> bool:
            """The victim is past the first checkpoint of a cell that is not finished."""
            for cell, tries in _attempts(out).items():
                mine = [t for t in tries if t["pid"] == victim.pid]
                if mine and not (out / "cells" / cell / "cell.json").exists() and \
                        (out / "cells" / cell / "run.partial" / "checkpoint.pt").exists():
                    return True
            return False

        _wait(lambda: in_a_cell() or driver.poll() is not None, 120, "a cell in progress on the first worker")
        assert driver.poll() is None, "the sweep ended before a worker could be killed: make the cells longer"
        victim.kill()
        victim.wait(timeout=30)
    _, err = driver.communicate(timeout=300)
    assert driver.returncode == 0, err.decode()[-2000:]
    return sweep, out


def test_a_sweep_on_a_scheduler_with_a_worker_killed_gives_the_local_clusters_table(tmp_path, reference0,
                                                                                     processes, capsys):
    sweep, out = _cluster_sweep(tmp_path, reference0, processes, episodes=14, kill=True)
    table = pd.read_parquet(out / "results.parquet")
    assert sorted(table["cell"]) == sorted(set(table["cell"])) and len(table) == 3   # no cell counted twice
    assert (table["status"] == "ok").all()
    lost = table[table["attempts"] > 1]
    assert len(lost) == 1, table[["cell", "attempts", "worker"]]       # the killed worker's cell ran again
    # ... continuing from its checkpoint, on the other worker
    tries = _attempts(out)[lost["cell"].iloc[0]]
    assert len({t["pid"] for t in tries}) == 2
    doc = json.loads((out / "cells" / lost["cell"].iloc[0] / "run" / "policy.json").read_text())
    assert doc["provenance"]["parameters"]["resumed_after_episodes"][0] >= 2
    # The same sweep on the local cluster: the same numbers per cell.
    local = tmp_path / "local"
    assert main(["sweep", str(sweep), "--out", str(local), "--workers", "2"]) == 0
    capsys.readouterr()
    pd.testing.assert_frame_equal(_numbers(out / "results.parquet"), _numbers(local / "results.parquet"),
                                  check_exact=True)
