"""`chladni train` and `chladni evaluate` on tiny runs: outputs, determinism, bad input, the run folder (refused
when it exists, replaced only when complete, independent of the working directory). Checkpoints and resume are in
tests/runs/test_resume.py."""

from __future__ import annotations

import json
import os

import pandas as pd
import pytest

from pipelines._common import default_of
from pipelines.cli import main

#: Fast settings per algorithm (the RBF learner is fast as it is).
FAST = {"nfq": [],
        "nfq-mlp": ["--set", "iterations=2", "--set", "steps_per_iteration=20", "--set", "hidden=[16,16]",
                    "--set", "batch_size=128"],
        "nfq-paper": ["--set", "lm_iterations=5"]}


@pytest.fixture(scope="module")
def plate(tmp_path_factory, reference0):
    path = tmp_path_factory.mktemp("plate") / "ref.parquet"
    reference0.write(path)
    return path


def _train(plate, out, algo="nfq", seed=0, extra=()):
    return main(["train", "--model", str(plate), "--start", "10,10", "--target", "20,10", "--episodes", "2",
                 "--max-plays", "20", "--eval-every", "1", "--eval-rollouts", "2", "--eval-max-plays", "20",
                 "--algo", algo, "--seed", str(seed), "--out", str(out), *extra])


@pytest.mark.parametrize("algo", ["nfq", "nfq-mlp", "nfq-paper"])
def test_train_writes_policy_and_learning_log(plate, tmp_path, capsys, algo):
    assert _train(plate, tmp_path / "run", algo, extra=FAST[algo]) == 0
    assert "greedy evaluation" in capsys.readouterr().out
    doc = json.loads((tmp_path / "run" / "policy.json").read_text())
    assert doc["algo"] == algo and doc["episodes"] == 2 and doc["n_notes"] == 52 and doc["version"] == 4
    assert doc["training"]["max_plays"] == 20 and set(doc["checkpoints"]) == {"1", "2"}
    # The plate model relative to the run folder (the run's parent's sibling here), with its sha256.
    assert doc["model"]["path"] == os.path.relpath(plate, tmp_path / "run")
    assert doc["model"]["absolute"] == str(plate.resolve()) and len(doc["model"]["sha256"]) == 64
    # The task once, and the run's spec from the folder as the command line gave it.
    from chladni_models.runs.folder import RunFolder

    assert "env" not in doc and doc["task"]["start_mm"] == [[10.0, 10.0]]
    spec = RunFolder(tmp_path / "run").spec
    assert (spec.algo, spec.episodes, spec.max_plays, spec.start_mode, spec.model_sha256) == \
        (algo, 2, 20, "box", doc["model"]["sha256"])
    assert not (tmp_path / "run.partial").exists()
    assert doc["checkpoints"]["2"]["max_plays"] == 20
    assert doc["task"]["target_mm"] == [[20.0, 10.0]]
    assert (tmp_path / "run" / "policy.pt").exists() and (tmp_path / "run" / "q_snapshots.pt").exists()
    log = pd.read_parquet(tmp_path / "run" / "learning_log.parquet")
    assert list(log["episode"]) == [1, 2]
    for col in ("return_mm", "plays", "n_transitions", "delta_q", "eval_success_rate", "eval_return_60"):
        assert col in log.columns
    assert log["n_transitions"].is_monotonic_increasing and (log["plays"] <= 20).all()
    assert log["delta_q"].notna().all() and log["eval_return_60"].notna().all()


def test_evaluate_json_is_deterministic_and_has_the_keys(plate, tmp_path, capsys):
    assert _train(plate, tmp_path / "run") == 0
    capsys.readouterr()
    args = ["evaluate", str(tmp_path / "run"), "--model", str(plate), "--rollouts", "3", "--max-plays", "40",
            "--baselines", "random,greedy", "--seed", "3", "--json"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert main([*args, "--out", str(tmp_path / "evaluation.json")]) == 0
    second = capsys.readouterr().out
    assert first == second
    doc = json.loads(first)
    for key in ("success_rate", "median_plays", "return_60"):
        assert key in doc and key in doc["baselines"]["greedy"]
    assert set(doc["baselines"]) == {"random", "greedy"}
    keys = set()
    stack = [doc]
    while stack:
        d = stack.pop()
        keys |= set(d)
        stack += [v for v in d.values() if isinstance(v, dict)]
    timing = ("time", "elapsed", "duration", "seconds")
    # What it was made of is named by content (and the model's file name), never by path or time.
    from chladni_models.plates.model import PlateModel

    assert doc["model_sha256"] == PlateModel.read(plate).fingerprint() and doc["model_name"] == plate.name
    assert doc["policy_sha256"] == json.loads((tmp_path / "run" / "policy.json").read_text())["weights"]["sha256"]
    identity = {"model_sha256", "model_name", "policy_sha256"}
    assert not [k for k in keys - identity if k.endswith("_s") or "path" in k or "model" in k or k in timing]
    assert json.loads((tmp_path / "evaluation.json").read_text()) == doc
    # The same training seed gives the same policy and so the same evaluation.
    assert _train(plate, tmp_path / "run2") == 0
    capsys.readouterr()
    assert main([*args[:1], str(tmp_path / "run2"), *args[2:]]) == 0
    again = json.loads(capsys.readouterr().out)
    assert {k: v for k, v in again.items() if k != "baselines"} == {k: v for k, v in doc.items() if k != "baselines"}


def test_bad_input_exits_2(plate, tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "missing"), "--model", str(plate)]) == 2
    assert "no such run folder" in capsys.readouterr().err
    assert _train(plate, tmp_path / "run", extra=["--set", "no_such_setting=1"]) == 2
    assert "no_such_setting" in capsys.readouterr().err
    # A field of another algorithm is not a setting of this one: the RBF learner has no gamma (gamma is 0).
    assert _train(plate, tmp_path / "run", extra=["--set", "gamma=0.9"]) == 2
    assert "unknown nfq setting(s): gamma" in capsys.readouterr().err
    assert _train(plate, tmp_path / "run", algo="nfq-mlp", extra=["--set", "rbf_ridge=0.1"]) == 2
    assert "rbf_ridge" in capsys.readouterr().err
    assert main(["train", "--model", str(plate), "--start", "10,10;20,20", "--target", "20,10",
                 "--out", str(tmp_path / "r")]) == 2
    assert not (tmp_path / "r").exists()
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "policy.json").write_text("{not json")
    assert main(["evaluate", str(tmp_path / "bad"), "--model", str(plate)]) == 2
    assert "corrupt policy" in capsys.readouterr().err


def test_report_renders_a_self_contained_page(plate, tmp_path, capsys):
    assert _train(plate, tmp_path / "run") == 0
    capsys.readouterr()
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "run"), "--model", str(plate), "--truth", str(plate), "--rollouts", "2",
                 "--dp-grid", "41", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().endswith("index.html")
    page = (out / "index.html").read_text()
    assert page.count("data:image/png;base64,") >= 5 and "<table>" in page and "dp" in page
    for png in ("fields", "delta_q", "return_60", "q_maps", "trajectories"):
        assert (out / f"{png}.png").stat().st_size > 1000
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["evaluation"]["baselines"]) == {"random", "greedy", "dp"}
    assert metrics["fit_vs_truth"]["median_relative_rmse"] == 0.0


def test_train_options_take_their_defaults_from_where_they_are_defined(plate, tmp_path, capsys):
    from chladni_models.core.task import TOLERANCE_MM, TRAIN_MAX_PLAYS
    from chladni_models.learning import ALGORITHMS, DEFAULT_ALGORITHM, train
    from pipelines.cli import build_parser

    required = ["train", "--model", "m", "--start", "1,1", "--target", "2,2", "--out", "o"]
    args = build_parser("train").parse_args(required)
    assert args.tolerance_mm == TOLERANCE_MM and args.max_plays == TRAIN_MAX_PLAYS
    assert args.algo == DEFAULT_ALGORITHM and args.episodes is None
    for option in ("eval_every", "eval_rollouts", "eval_max_plays"):
        assert getattr(args, option) == default_of(train, option)
    for name in ALGORITHMS:                                   # the choices are the registry's names
        assert build_parser("train").parse_args([*required, "--algo", name]).algo == name
    with pytest.raises(SystemExit):
        build_parser("train").parse_args([*required, "--algo", "nfq-rbf"])
    # Without --episodes the algorithm's default number of episodes is trained.
    assert main(["train", "--model", str(plate), "--start", "10,10", "--target", "20,10", "--max-plays", "5",
                 "--eval-every", "20", "--eval-rollouts", "1", "--eval-max-plays", "5",
                 "--out", str(tmp_path / "run")]) == 0
    capsys.readouterr()
    doc = json.loads((tmp_path / "run" / "policy.json").read_text())
    assert doc["episodes"] == ALGORITHMS["nfq"].default_episodes == 20


def _tree(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_an_existing_run_folder_is_refused_and_replaced_only_with_force_once_complete(plate, tmp_path, capsys,
                                                                                     monkeypatch):
    run = tmp_path / "run"
    assert _train(plate, run, seed=0) == 0
    before = _tree(run)
    assert _train(plate, run, seed=1) == 2
    assert f"{run}: exists; use --force" in capsys.readouterr().err
    assert _tree(run) == before
    # A --force run that fails (here: interrupted) leaves the old run byte for byte, and its own progress aside.
    from chladni_models.learning import RBFLearner

    def interrupted(self, batch):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(RBFLearner, "add_episode", interrupted)
        assert _train(plate, run, seed=1, extra=["--force"]) == 130
    assert _tree(run) == before and (tmp_path / "run.partial").is_dir()
    assert main(["train", "--resume", str(run)]) == 0     # the interrupted run's --force is kept
    assert _tree(run) != before and json.loads((run / "policy.json").read_text())["seed"] == 1
    assert not (tmp_path / "run.partial").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]     # no temporary folders left beside it


@pytest.mark.parametrize(("algo", "setting", "message"), [
    ("plan", "greedy_fraction=2", "--set: greedy_fraction must be in [0, 1], got 2"),
    ("plan", "lattice_mm=0", "--set: lattice_mm must be > 0, got 0"),
    ("plan", "rbf_spacing_mm=-2", "--set: rbf_spacing_mm must be > 0, got -2"),
    ("plan", "loss_plays=NaN", "--set: loss_plays must be finite, got NaN"),
    ("plan", "epsilon=true", "--set: epsilon must be a number, got true"),
    ("plan", "plan_every=2.5", "--set: plan_every must be an integer, got 2.5"),
    ("plan", 'combine="mean"', '--set: combine must be one of "summed", "squared", got "mean"'),
    ("nfq", "explore_goal_steps=0", "--set: explore_goal_steps must be >= 1, got 0"),
    ("nfq-mlp", "hidden=[16,0]", "--set: hidden must be a list of entries in [1, 4096], got [16, 0]"),
    # Too large for the task: found when the learner is built, after the run folder's place was taken.
    ("plan", "lattice_mm=0.01", "the plan configuration: lattice_mm 0.01 over the 26 x 16 mm box gives "
                                "4,164,201 lattice nodes (at most 100,000)"),
    ("nfq", "rbf_spacing_mm=0.2", "the nfq configuration: rbf_spacing_mm 0.2 over the 26 x 16 mm box gives "
                                  "10,611 features per note"),
])
def test_a_bad_setting_is_one_line_and_leaves_an_existing_run_as_it_was(plate, tmp_path, capsys, algo, setting,
                                                                         message):
    run = tmp_path / "run"
    assert _train(plate, run) == 0
    before = _tree(run)
    capsys.readouterr()
    assert _train(plate, run, algo=algo, extra=["--set", setting, "--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"chladni train: error: {message}") and len(err.splitlines()) == 1, err
    assert "Traceback" not in err and "cannot resume" not in err
    assert _tree(run) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]     # no partial run or temporary folder left


def test_more_evaluation_rollouts_than_memory_holds_are_refused(plate, tmp_path, capsys):
    assert _train(plate, tmp_path / "run", extra=["--eval-rollouts", "100001"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "chladni train: error: --eval-rollouts must be at most 100,000 (they are played together), got 100001"]
    assert not list(tmp_path.iterdir())
    from chladni_models.runs.training import new_run

    for key, value, message in (("eval_rollouts", 100_001, "eval_rollouts must be at most 100000"),
                                ("seed", 2**32, "seed must be 0 to 4294967295"), ("seed", -1, "seed must be 0")):
        with pytest.raises(ValueError, match=message):
            new_run(tmp_path / "run", plate, [(10, 10)], [(20, 10)], **{key: value})
    assert not list(tmp_path.iterdir())


def test_a_mistyped_out_fails_before_the_model_is_read_or_anything_trained(plate, tmp_path, capsys, monkeypatch):
    import functools

    import chladni_models.learning

    @functools.wraps(chladni_models.learning.train)          # the options take their defaults from its signature
    def never(*args, **kwargs):
        raise AssertionError("trained despite a bad --out")

    monkeypatch.setattr(chladni_models.learning, "train", never)
    existing = tmp_path / "real.parquet"
    existing.write_bytes(b"a plate model")
    args = ["train", "--model", str(tmp_path / "missing.parquet"), "--start", "10,10", "--target", "20,10",
            "--out", str(existing)]
    assert main(args) == 2
    assert f"{existing}: is a file; give a folder" in capsys.readouterr().err
    assert existing.read_bytes() == b"a plate model" and sorted(p.name for p in tmp_path.iterdir()) == ["real.parquet"]
    assert main([*args[:-1], str(tmp_path / "run")]) == 2        # a good --out: now the model is read
    assert "missing.parquet: no such file" in capsys.readouterr().err
    assert main(["train", "--start", "10,10", "--out", str(tmp_path / "run")]) == 2
    assert "--model, --target required (or --resume RUN_DIR" in capsys.readouterr().err


def test_eval_every_0_trains_without_evaluations(plate, tmp_path, capsys):
    args = ["train", "--model", str(plate), "--start", "10,10", "--target", "20,10", "--episodes", "3",
            "--max-plays", "20", "--eval-every", "0", "--out", str(tmp_path / "run")]
    assert main(args) == 0
    assert "no greedy evaluation (--eval-every 0)" in capsys.readouterr().out
    doc = json.loads((tmp_path / "run" / "policy.json").read_text())
    log = pd.read_parquet(tmp_path / "run" / "learning_log.parquet")
    assert doc["checkpoints"] == {} and len(log) == 3 and log["eval_success_rate"].isna().all()
    assert main([*args[:-3], "-1", "--out", str(tmp_path / "r2")]) == 2
    assert "--eval-every must be at least 0, got -1" in capsys.readouterr().err


def test_same_seed_same_files(plate, tmp_path):
    """policy.pt and q_snapshots.pt are the same bytes for the same seed (torch names its archive after the
    file: they are serialised in memory first), so policy.json's weights checksum is reproducible too."""
    assert _train(plate, tmp_path / "a") == 0 and _train(plate, tmp_path / "b") == 0
    for name in ("policy.pt", "q_snapshots.pt"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_a_run_folder_works_from_any_folder_and_names_its_model_when_it_is_missing(plate, tmp_path, capsys,
                                                                                  monkeypatch):
    work = tmp_path / "work"
    (work / "models").mkdir(parents=True)
    model = work / "models" / "plate.parquet"
    model.write_bytes(plate.read_bytes())
    monkeypatch.chdir(work)
    assert main(["train", "--model", "models/plate.parquet", "--start", "10,10", "--target", "20,10",
                 "--episodes", "2", "--max-plays", "20", "--eval-every", "1", "--eval-rollouts", "2",
                 "--eval-max-plays", "20", "--out", "runs/run"]) == 0
    doc = json.loads((work / "runs" / "run" / "policy.json").read_text())
    assert doc["model"]["path"] == "../../models/plate.parquet"
    # The report finds the model the run was trained on from another folder (policy.json's path is the run's).
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    capsys.readouterr()
    assert main(["report", str(work / "runs" / "run"), "--rollouts", "1", "--dp-grid", "21", "--out", "rep"]) == 0
    assert (elsewhere / "rep" / "index.html").is_file()
    # Moved together, the run and its model still find each other (the absolute path is only the fallback).
    os.replace(work, tmp_path / "moved")
    from chladni_models.runs.folder import load_policy, run_model_path

    run = tmp_path / "moved" / "runs" / "run"
    assert run_model_path(run, load_policy(run)[1]) == run / "../../models/plate.parquet"
    (tmp_path / "moved" / "models" / "plate.parquet").unlink()
    with pytest.raises(Exception, match="names the plate model ../../models/plate.parquet, which is missing"):
        run_model_path(run, load_policy(run)[1])


def test_a_policy_without_its_training_block_or_with_corrupt_weights_is_one_line_naming_the_file(plate, tmp_path,
                                                                                                   capsys):
    import hashlib

    run = tmp_path / "run"
    assert _train(plate, run) == 0
    capsys.readouterr()
    path = run / "policy.json"
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({k: v for k, v in doc.items() if k != "training"}))
    assert main(["evaluate", str(run), "--model", str(plate)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"chladni evaluate: error: {path}: corrupt policy description (no 'training')"
    garbage = b"not a torch file at all"
    (run / "policy.pt").write_bytes(garbage)
    checksum = hashlib.sha256(garbage).hexdigest()
    path.write_text(json.dumps({**doc, "weights": {"file": "policy.pt", "sha256": checksum}}))
    assert main(["evaluate", str(run), "--model", str(plate)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"chladni evaluate: error: {run / 'policy.pt'}: unreadable policy weights (")
    assert len(err.splitlines()) == 1 and "Traceback" not in err


def test_training_runs_blas_on_one_thread(plate, tmp_path, monkeypatch):
    """The learners' matrices are small: OpenBLAS's threads made 200 episodes 2.5-6 times slower (and changed
    the last bits for several particles), so chladni train pins BLAS to one thread while it trains."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import functools

    import chladni_models.learning

    original = chladni_models.learning.train
    seen = []

    @functools.wraps(original)
    def train(*args, **kwargs):
        seen.extend(i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas")
        return original(*args, **kwargs)

    monkeypatch.setattr(chladni_models.learning, "train", train)
    assert _train(plate, tmp_path / "run") == 0
    assert seen and set(seen) == {1}


def test_the_library_trains_the_cli_run_on_an_injected_environment(plate, tmp_path, capsys):
    """chladni_models.runs.training is what chladni train does: the same run folder from the library, also when the
    environments are built by the caller (here a PlateEnv over a simulated rig, as a real rig would be passed)."""
    from chladni_models.plates.model import PlateModel
    from chladni_models.runs.training import new_run, rig_envs, run_summary, train_run
    from chladni_models.simulation.env import SimulatedRig
    from chladni_models.simulation.simulator import Simulator

    assert _train(plate, tmp_path / "cli", seed=3) == 0
    line = capsys.readouterr().out.strip()
    options = {"episodes": 2, "max_plays": 20, "eval_every": 1, "eval_rollouts": 2, "eval_max_plays": 20, "seed": 3}
    run = new_run(tmp_path / "lib", plate, [(10, 10)], [(20, 10)], **options)
    made = []

    def make_env(**kwargs):
        made.append(kwargs)
        return rig_envs(SimulatedRig(Simulator(PlateModel.read(plate))), run.options)(**kwargs)

    result = train_run(run, make_env=make_env)
    assert made == [{"start_mode": "box", "max_plays": 20}, {"start_mode": "fixed", "max_plays": 20}]
    assert run_summary(run, result) == line.replace(str(tmp_path / "cli"), str(tmp_path / "lib"))
    for name in ("policy.pt", "q_snapshots.pt"):
        assert (tmp_path / "lib" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes()
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "lib" / "learning_log.parquet"),
                                  pd.read_parquet(tmp_path / "cli" / "learning_log.parquet"), check_exact=True)
    with pytest.raises(Exception, match="exists; use --force"):
        new_run(tmp_path / "lib", plate, [(10, 10)], [(20, 10)])
