"""Checkpoints and resume: a run interrupted after k episodes and resumed gives exactly the numbers (learning log,
weights, evaluations, every bit of the learner's state) of an uninterrupted run with the same seed, in the library
(``learning.train(..., resume=)``) and from the command line (``chladni train --resume``), for each algorithm."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import pandas as pd
import pytest
import torch

from chladni_models import learning
from chladni_models.core.task import Task
from chladni_models.runs.folder import CHECKPOINT_FILE, TRAINING_FILE, partial_path, training_lock
from chladni_models.simulation.env import ENV_ID
from pipelines.cli import main

torch.set_num_threads(1)

START, TARGET = [(10.0, 10.0)], [(22.0, 10.0)]
#: Fast settings per algorithm (library runs).
FAST = {"nfq": {"epsilon_decay_episodes": 3},
        "nfq-mlp": {"iterations": 2, "steps_per_iteration": 10, "batch_size": 64, "hidden": [8, 8],
                    "epsilon_decay_episodes": 3},
        "nfq-paper": {"lm_iterations": 4},
        "plan": {"lattice_mm": 2.0, "plan_every": 2, "plan_dense_episodes": 2}}
#: The same as --set options.
FAST_CLI = {algo: [w for k, v in values.items() for w in ("--set", f"{k}={json.dumps(v)}")]
            for algo, values in FAST.items()}


class Stop(KeyboardInterrupt):
    """The interrupt of these tests (a KeyboardInterrupt, as Ctrl-C and SIGTERM arrive in the CLI)."""


class StopAtEpisode(gymnasium.Wrapper):
    """Raises :class:`Stop` at the first play of episode ``episode`` (in the middle of the run's work)."""

    def __init__(self, env, episode):
        super().__init__(env)
        self.stop_at, self.resets = episode, 0

    def reset(self, **kwargs):
        self.resets += 1
        return self.env.reset(**kwargs)

    def step(self, action):
        if self.resets == self.stop_at:
            raise Stop
        return self.env.step(action)


def _assert_same(a, b, where="state"):
    """Equal nested dicts/lists of tensors, arrays and plain values (NaN equals NaN), bit for bit."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where, strict=True)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        np.testing.assert_equal(a, b, err_msg=where)


# ---------------------------------------------------------------------------------------------- the library
def _library_run(model, algo, episodes, *, stop_at=None, resume=None):
    """One training run on fresh environments (as a new process builds them); returns (result or None, states)."""
    kw = {"model": model, "start": START, "target": TARGET, "tolerance_mm": 1.5}
    env = gymnasium.make(ENV_ID, max_episode_steps=25, start_mode="box", **kw)
    if stop_at is not None:
        env = StopAtEpisode(env, stop_at)
    eval_env = gymnasium.make(ENV_ID, max_episode_steps=25, start_mode="fixed", **kw)
    task = Task.from_env(env, TARGET, 1.5, start_mm=START)
    states = []
    try:
        result = learning.train(env, task, learning.config_from_dict(algo, FAST[algo]), episodes, seed=5,
                                max_plays=25, eval_env=eval_env, eval_every=3, eval_rollouts=2, eval_max_plays=25,
                                snapshot_episodes=(1, 2, 5, 8), checkpoint_every=2, on_checkpoint=states.append,
                                resume=resume)
    except Stop:
        return None, states
    return result, states


def _through_a_file(state):
    """The state as the CLI saves and reads it (torch.save, torch.load with weights_only)."""
    buffer = io.BytesIO()
    torch.save(state.to_dict(), buffer)
    buffer.seek(0)
    return learning.TrainingState.from_dict(torch.load(buffer, weights_only=True))


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_a_resumed_run_gives_exactly_the_numbers_of_an_uninterrupted_one(reference0, algo):
    full, full_states = _library_run(reference0, algo, 9)
    # Interrupted in the middle of episode 6: the last checkpoint is after episode 4, episode 5 is lost and redone.
    cut, states = _library_run(reference0, algo, 9, stop_at=6)
    assert cut is None and [s.episode for s in states] == [2, 4]
    resumed, later = _library_run(reference0, algo, 9, resume=_through_a_file(states[-1]))
    assert [s.episode for s in later] == [6, 8, 9]
    assert resumed.log == full.log and len(full.log) == 9
    _assert_same({k: v.as_dict() for k, v in resumed.checkpoints.items()},
                 {k: v.as_dict() for k, v in full.checkpoints.items()}, "checkpoints")
    _assert_same(resumed.q_snapshots, full.q_snapshots, "q_snapshots")
    _assert_same(resumed.learner.state_dict(), full.learner.state_dict(), "weights")
    # Every bit of the learner's state (transitions, statistics, optimiser, generators, exploration) too.
    _assert_same(resumed.learner.training_state(), full.learner.training_state(), "learner")
    _assert_same(later[-1].to_dict(), full_states[-1].to_dict(), "final checkpoint")


def test_taking_checkpoints_changes_nothing_and_the_last_one_is_the_result(reference0):
    result, states = _library_run(reference0, "nfq", 5)
    kw = {"model": reference0, "start": START, "target": TARGET, "tolerance_mm": 1.5}
    env = gymnasium.make(ENV_ID, max_episode_steps=25, start_mode="box", **kw)
    eval_env = gymnasium.make(ENV_ID, max_episode_steps=25, start_mode="fixed", **kw)
    task = Task.from_env(env, TARGET, 1.5, start_mm=START)
    plain = learning.train(env, task, learning.config_from_dict("nfq", FAST["nfq"]), 5, seed=5, max_plays=25,
                           eval_env=eval_env, eval_every=3, eval_rollouts=2, eval_max_plays=25,
                           snapshot_episodes=(1, 2, 5, 8))
    assert plain.log == result.log and [s.episode for s in states] == [2, 4, 5]
    _assert_same(plain.learner.training_state(), result.learner.training_state())
    # A state of the finished run resumes to the same result without playing another episode.
    again, none = _library_run(reference0, "nfq", 5, resume=states[-1])
    assert again.log == result.log and none == []


def test_a_state_of_another_algorithm_or_past_the_run_is_refused(reference0):
    _, states = _library_run(reference0, "nfq", 4)
    with pytest.raises(learning.TrainingStateError, match="not of 'nfq-paper'"):
        _library_run(reference0, "nfq-paper", 4, resume=states[0])
    with pytest.raises(learning.TrainingStateError, match="cannot resume a run of 3 episodes after episode 4"):
        _library_run(reference0, "nfq", 3, resume=states[-1])


# ---------------------------------------------------------------------------------------------- the command line
@pytest.fixture(scope="module")
def plate(tmp_path_factory, reference0):
    path = tmp_path_factory.mktemp("plate") / "ref.parquet"
    reference0.write(path)
    return path


def _args(plate, algo="nfq", episodes=7, seed=2):
    return ["train", "--model", str(plate), "--start", "10,10", "--target", "22,10", "--episodes", str(episodes),
            "--max-plays", "25", "--eval-every", "3", "--eval-rollouts", "2", "--eval-max-plays", "25",
            "--algo", algo, "--seed", str(seed), "--checkpoint-every", "2", *FAST_CLI[algo]]


def _assert_same_run(a: Path, b: Path) -> None:
    """Two run folders with the same numbers: learning log, weights, Q snapshots and evaluations."""
    pd.testing.assert_frame_equal(pd.read_parquet(a / "learning_log.parquet"),
                                  pd.read_parquet(b / "learning_log.parquet"), check_exact=True)
    for name in ("policy.pt", "q_snapshots.pt"):
        _assert_same(torch.load(a / name, weights_only=True), torch.load(b / name, weights_only=True), name)
    doc_a, doc_b = (json.loads((d / "policy.json").read_text()) for d in (a, b))
    assert doc_a["checkpoints"] and doc_a["checkpoints"] == doc_b["checkpoints"]
    assert {k: v for k, v in doc_a.items() if k not in ("provenance", "model")} == \
        {k: v for k, v in doc_b.items() if k not in ("provenance", "model")}


def _interrupt_learning_at(monkeypatch, algo, episode, exc=KeyboardInterrupt):
    """Make the learner of ``algo`` raise ``exc`` when it is given episode ``episode`` (after playing it)."""
    cls = learning.ALGORITHMS[algo].learner_class
    original = cls.add_episode

    def add_episode(self, batch):
        if self.episode + 1 == episode:
            raise exc
        original(self, batch)

    monkeypatch.setattr(cls, "add_episode", add_episode)


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_chladni_train_resume_continues_an_interrupted_run_exactly(plate, tmp_path, capsys, monkeypatch, algo):
    assert main([*_args(plate, algo), "--out", str(tmp_path / "full")]) == 0
    assert not partial_path(tmp_path / "full").exists()          # removed once the run folder is in place
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        _interrupt_learning_at(patch, algo, 6)
        assert main([*_args(plate, algo), "--out", str(run)]) == 130
    err = capsys.readouterr().err
    assert f"keeps the run up to episode 4: continue with chladni train --resume {run}" in err
    assert not run.exists() and (partial_path(run) / CHECKPOINT_FILE).is_file()
    assert main(["train", "--resume", str(run)]) == 0
    assert "continuing after episode 4 of 7" in capsys.readouterr().err
    assert not partial_path(run).exists()
    _assert_same_run(tmp_path / "full", run)
    doc = json.loads((run / "policy.json").read_text())
    assert doc["provenance"]["parameters"]["resumed_after_episodes"] == [4]


def test_sigterm_during_training_exits_143_and_resumes(plate, tmp_path, capsys, monkeypatch):
    from pipelines.cli import _Terminated

    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        _interrupt_learning_at(patch, "nfq", 3, _Terminated)
        assert main([*_args(plate), "--out", str(run)]) == 143
    assert "terminated" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--checkpoint-every", "3"]) == 0   # not an option of the numbers
    assert main([*_args(plate), "--out", str(tmp_path / "full")]) == 0
    _assert_same_run(tmp_path / "full", run)


def test_an_interrupt_before_the_first_checkpoint_resumes_from_the_start(plate, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        _interrupt_learning_at(patch, "nfq", 2)
        assert main([*_args(plate), "--out", str(run)]) == 130
    assert "no checkpoint yet" in capsys.readouterr().err
    assert not (partial_path(run) / CHECKPOINT_FILE).exists() and (partial_path(run) / TRAINING_FILE).is_file()
    assert main(["train", "--resume", str(run)]) == 0
    assert "training from the first episode" in capsys.readouterr().err
    assert main([*_args(plate), "--out", str(tmp_path / "full")]) == 0
    _assert_same_run(tmp_path / "full", run)


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def interrupted(plate, tmp_path, monkeypatch, capsys):
    """A run interrupted during episode 6 (last checkpoint after 4): its folder RUN (absent) and RUN.partial."""
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        _interrupt_learning_at(patch, "nfq", 6)
        assert main([*_args(plate), "--out", str(run)]) == 130
    capsys.readouterr()
    return run


def test_resume_refuses_options_that_differ_from_the_runs_own(interrupted, plate, capsys):
    partial = partial_path(interrupted)
    before = _tree(partial)
    assert main(["train", "--resume", str(interrupted), "--seed", "3", "--episodes", "7", "--start", "10,10",
                 "--set", "rbf_ridge=0.5", "--set", "epsilon_decay_episodes=3"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(partial / TRAINING_FILE) in err
    assert "--seed 3 (the run has 2)" in err and "--set rbf_ridge=0.5 (the run has 0.02)" in err
    assert "episodes" not in err and "epsilon_decay" not in err and "--start" not in err   # these agree
    assert main(["train", "--resume", str(interrupted), "--algo", "nfq-paper"]) == 2
    assert "--algo nfq-paper (the run has nfq)" in capsys.readouterr().err
    assert main(["train", "--resume", str(interrupted), "--out", str(interrupted.parent / "other")]) == 2
    assert "give only --resume" in capsys.readouterr().err
    other = interrupted.parent / "other.parquet"
    other.write_bytes(plate.read_bytes() + b"\0")
    assert main(["train", "--resume", str(interrupted), "--model", str(other)]) == 2
    assert "is not the plate model the run was trained on" in capsys.readouterr().err
    assert _tree(partial) == before
    # The same options given again, and the model by another path with the same bytes, are accepted.
    same = interrupted.parent / "copy.parquet"
    same.write_bytes(plate.read_bytes())
    assert main(["train", "--resume", str(interrupted), "--seed", "2", "--model", str(same)]) == 0


def test_a_new_run_is_refused_where_an_interrupted_one_waits(interrupted, plate, capsys):
    partial = partial_path(interrupted)
    before = _tree(partial)
    for extra in ([], ["--force"]):
        assert main([*_args(plate), "--out", str(interrupted), *extra]) == 2
        err = capsys.readouterr().err
        assert f"{partial}: holds an interrupted run" in err and f"--resume {interrupted}" in err
    assert _tree(partial) == before


def test_a_partial_folder_left_over_beside_a_finished_run_is_named_and_can_rebuild_it(plate, tmp_path, capsys,
                                                                                       monkeypatch):
    import shutil

    run = tmp_path / "run"
    with monkeypatch.context() as patch:      # killed after the swap, before RUN_DIR.partial was removed
        patch.setattr(shutil, "rmtree", lambda path, **kw: (_ for _ in ()).throw(KeyboardInterrupt))
        assert main([*_args(plate), "--out", str(run)]) == 130
    assert (run / "policy.json").is_file() and (partial_path(run) / CHECKPOINT_FILE).is_file()
    before = _tree(run)
    capsys.readouterr()
    assert main(["train", "--resume", str(run)]) == 2
    assert f"{partial_path(run)}: is left over beside the finished run {run}" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--force"]) == 0      # from the final checkpoint: no training
    assert not partial_path(run).exists()
    assert {k: v for k, v in _tree(run).items() if k != "policy.json" and "log" not in k} == \
        {k: v for k, v in before.items() if k != "policy.json" and "log" not in k}


def test_nothing_to_resume_is_said_clearly(plate, tmp_path, capsys):
    assert main(["train", "--resume", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert f"nothing to resume: no interrupted run at {tmp_path / 'none.partial'}" in err
    assert main([*_args(plate, episodes=2), "--out", str(tmp_path / "done")]) == 0
    capsys.readouterr()
    assert main(["train", "--resume", str(tmp_path / "done")]) == 2
    assert "is a finished run" in capsys.readouterr().err


def test_resume_says_where_the_model_went_or_that_it_changed(interrupted, plate, tmp_path, capsys):
    moved = tmp_path / "moved.parquet"
    plate.rename(moved)
    try:
        assert main(["train", "--resume", str(interrupted)]) == 2
        err = capsys.readouterr().err
        assert str(partial_path(interrupted) / TRAINING_FILE) in err and "which is missing" in err
        plate.write_bytes(moved.read_bytes()[:-1] + b"x")
        assert main(["train", "--resume", str(interrupted)]) == 2
        assert "has changed since training" in capsys.readouterr().err
    finally:
        os.replace(moved, plate)


def test_a_run_being_trained_is_not_resumed_twice(interrupted, capsys):
    with training_lock(partial_path(interrupted)):
        assert main(["train", "--resume", str(interrupted)]) == 2
    assert "is being trained by another chladni train" in capsys.readouterr().err


def test_a_corrupt_checkpoint_is_named(interrupted, capsys):
    checkpoint = partial_path(interrupted) / CHECKPOINT_FILE
    checkpoint.write_bytes(checkpoint.read_bytes()[:1000])
    assert main(["train", "--resume", str(interrupted)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"chladni train: error: {checkpoint}: unreadable checkpoint") and len(err.splitlines()) == 1


def test_a_checkpoint_whose_learner_does_not_fit_is_named(interrupted, capsys):
    checkpoint = partial_path(interrupted) / CHECKPOINT_FILE
    data = torch.load(checkpoint, weights_only=True)
    data["state"]["learner"]["moment"] = data["state"]["learner"]["moment"][:, :-1]    # one RBF unit fewer
    torch.save(data, checkpoint)
    assert main(["train", "--resume", str(interrupted)]) == 2
    announce, error = capsys.readouterr().err.strip().splitlines()     # "resuming ...", then the one error line
    assert "resuming" in announce and "Traceback" not in error
    assert error.startswith(f"chladni train: error: {checkpoint}: cannot resume from it (training state: moment "
                            f"is float64 (52, 134, 3), expected float64 (52, 135, 3))"), error


# ---------------------------------------------------------------------------------------------- real signals
#: Runs the CLI in a child with Python's own Ctrl-C handler (a child of a non-interactive shell may inherit
#: SIGINT ignored, which would make the test pass for the wrong reason or hang).
_CHILD = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
          "from pipelines.cli import main; sys.exit(main(sys.argv[1:]))")


@pytest.mark.slow
@pytest.mark.parametrize(("algo", "signum", "code"), [("nfq", signal.SIGINT, 130), ("nfq", signal.SIGTERM, 143),
                                                      ("nfq-paper", signal.SIGTERM, 143)])
def test_a_real_signal_stops_a_training_process_and_resume_continues_it_exactly(plate, tmp_path, algo, signum,
                                                                                 code):
    args = [*_args(plate, algo, episodes=60), "--max-plays", "60", "--eval-every", "10", "--eval-max-plays", "60"]
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, *args, "--out", str(run)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    checkpoint = partial_path(run) / CHECKPOINT_FILE
    deadline = time.monotonic() + 120
    while not checkpoint.exists() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    child.send_signal(signum)
    _, err = child.communicate(timeout=120)
    assert child.returncode == code, err
    assert not run.exists() and checkpoint.exists()
    saved = torch.load(checkpoint, weights_only=True)["state"]["episode"]
    assert 2 <= saved < 60
    resumed = subprocess.run([sys.executable, "-c", _CHILD, "train", "--resume", str(run)], env=env,
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert main([*args, "--out", str(tmp_path / "full")]) == 0
    _assert_same_run(tmp_path / "full", run)
