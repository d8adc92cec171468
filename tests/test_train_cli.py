"""`chladni train` and `chladni evaluate` on tiny runs: outputs, determinism, bad input."""

from __future__ import annotations

import json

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
    assert doc["algo"] == algo and doc["episodes"] == 2 and doc["n_notes"] == 52 and doc["version"] == 2
    assert doc["env"]["max_episode_steps"] == 20 and set(doc["checkpoints"]) == {"1", "2"}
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
    assert not [k for k in keys if k.endswith("_s") or "path" in k or "model" in k or k in timing]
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
    from chladni_models.learning import ALGORITHMS, DEFAULT_ALGORITHM, train
    from chladni_models.task import TOLERANCE_MM, TRAIN_MAX_PLAYS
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
