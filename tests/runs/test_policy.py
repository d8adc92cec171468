"""Policy files (chladni_models.runs.folder): version 4 round trips, the plate model found from the run folder
(``run_model_path``), :class:`RunFolder`, version-3 run folders (the task twice, ``env``), version-2 ones (the
model as typed) and version-1 ones as the code before the learners were split wrote them (``algo "nfq"`` with
``config["network"]``), and broken run folders."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from chladni_models import learning
from chladni_models.core.errors import InputError
from chladni_models.core.fileio import sha256_file
from chladni_models.core.task import Task, progress_reward
from chladni_models.runs.folder import (
    POLICY_FILE,
    POLICY_VERSION,
    WEIGHTS_FILE,
    RunFolder,
    load_policy,
    model_record,
    run_model_path,
    save_policy,
)
from chladni_models.runs.spec import RunSpec

torch.set_num_threads(1)

TASK = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
N_NOTES = 4
SMALL = {"nfq": {}, "nfq-mlp": {"hidden": [8, 8], "iterations": 1, "steps_per_iteration": 5, "batch_size": 32},
         "nfq-paper": {"lm_iterations": 3}, "plan": {"lattice_mm": 2.0, "plan_every": 2, "plan_dense_episodes": 2}}

#: ``config`` of a version-1 ``algo "nfq"`` policy.json, as the old code wrote it (every field of its NFQConfig,
#: defaults; copied from a run of that code).
V1_NFQ_CONFIG = {
    "gamma": 0.0, "network": "auto", "objective": "auto", "rbf_spacing_mm": 2.0, "rbf_width_mm": 1.5,
    "rbf_margin_mm": 8.0, "loss_penalty": 1.0, "rbf_local_linear": False, "rbf_ridge": 0.02, "hidden": [64, 64],
    "ensemble": 2, "goal_conditioned": True, "direction_inputs": True, "fourier_features": 0, "fourier_scale": 3.0,
    "hindsight_future": 4, "hindsight_random": 2, "goal_margin_mm": 5.0, "iterations": 8, "steps_per_iteration": 60,
    "batch_size": 1024, "learning_rate": 0.003, "weight_decay": 0.0001, "double_q": True, "normalise_targets": True,
    "bootstrap_truncated": True, "count_bandwidth_mm": 1.5, "explore_bonus": 0.0, "greedy_penalty": 0.0,
    "explore_untried": False, "explore_goal_fraction": 0.5, "explore_goal_steps": 25, "epsilon_start": 1.0,
    "epsilon_end": 0.3, "epsilon_decay_episodes": 6}
#: ``config`` of a version-1 ``algo "nfq-paper"`` policy.json.
V1_PAPER_CONFIG = {
    "gamma": 0.9, "epsilon": 0.8, "epsilon_is_greedy_probability": True, "hidden": 7, "lm_iterations": 25,
    "lm_mu": 0.001, "lm_mu_decrease": 10.0, "lm_mu_increase": 10.0, "lm_mu_max": 10000000000.0, "lm_min_grad": 1e-07,
    "lm_rel_tol": 0.0001, "validation_fraction": 0.15, "max_fail": 6, "warm_start": True, "ridge": 0.0}


def _trained(algo: str, values: dict | None = None, seed: int = 0) -> learning.Learner:
    """A learner of ``algo`` after one episode of 60 random plays of 4 notes (nontrivial weights)."""
    learner = learning.make_learner(TASK, N_NOTES, learning.config_from_dict(algo, values or SMALL[algo]), seed)
    rng = np.random.default_rng(seed)
    xy = rng.uniform([10, 20], [30, 30], (60, 1, 2))
    after = xy + rng.normal(0.0, 0.5, xy.shape)
    goal = np.broadcast_to(TASK.target_mm, xy.shape).copy()
    learner.add_episode(learning.Transitions(xy, rng.integers(N_NOTES, size=60), progress_reward(xy, after, goal),
                                             after, np.zeros(60, bool), np.zeros(60, bool), goal))
    return learner


def _write_v1(run_dir, algo: str, config: dict, learner: learning.Learner) -> None:
    """A version-1 run folder: policy.pt (the state dict; its keys did not change) and policy.json as written then."""
    run_dir.mkdir()
    torch.save(learner.state_dict(), run_dir / WEIGHTS_FILE)
    doc = {"format": "chladni-nfq-policy", "version": 1, "algo": algo, "config": config, "task": TASK.to_dict(),
           "n_notes": N_NOTES, "seed": 0, "episodes": 1,
           "env": {"start": [[10.0, 25.0]], "target": [[30.0, 25.0]], "tolerance_mm": 1.5, "model": "plate.parquet",
                   "max_plays": 110, "start_mode": "box"},
           "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(run_dir / WEIGHTS_FILE)},
           "checkpoints": {"1": {"rollouts": 2, "success_rate": 0.0, "median_plays": float("nan")}},
           "provenance": {"producer": "chladni train"}}
    (run_dir / POLICY_FILE).write_text(json.dumps(doc, indent=2) + "\n")


#: Version 1-3's training environment's arguments, as chladni train stored them (the model is added per test).
ENV = {"start": [[10.0, 25.0]], "target": [[30.0, 25.0]], "tolerance_mm": 1.5, "max_episode_steps": 110,
       "start_mode": "box"}
#: The spec of the toy runs.
SPEC = RunSpec(start=((10.0, 25.0),), target=((30.0, 25.0),), episodes=1, seed=0)


def _save(run_dir, learner, model=None):
    """A version-4 run folder of ``learner`` (as chladni train writes it; ``model`` a path, or none)."""
    return save_policy(run_dir, learner, spec=SPEC, model=model, provenance={})


def _write_v3(run_dir, learner: learning.Learner, model) -> None:
    """A version-3 run folder as the code before the run specification wrote it: the task also in ``env``, the
    model record in ``env.model``, no ``training`` block."""
    run_dir.mkdir(parents=True)
    torch.save(learner.state_dict(), run_dir / WEIGHTS_FILE)
    doc = {"format": "chladni-nfq-policy", "version": 3, "algo": learner.algo,
           "config": learning.config_to_dict(learner.config), "task": TASK.to_dict(), "n_notes": N_NOTES, "seed": 0,
           "episodes": 1, "env": {**ENV, "max_episode_steps": 90, "model": model_record(model, run_dir)},
           "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(run_dir / WEIGHTS_FILE)}, "checkpoints": {},
           "provenance": {"producer": "chladni train", "parameters": {"eval_every": 3}}}
    (run_dir / POLICY_FILE).write_text(json.dumps(doc, indent=2) + "\n")


def _write_v2(run_dir, learner: learning.Learner, model: str) -> None:
    """A version-2 run folder as the code before the model record wrote it: env.model as typed on the command line
    (relative to the folder chladni train ran in), its sha256 only in the provenance."""
    run_dir.mkdir()
    torch.save(learner.state_dict(), run_dir / WEIGHTS_FILE)
    doc = {"format": "chladni-nfq-policy", "version": 2, "algo": learner.algo,
           "config": learning.config_to_dict(learner.config), "task": TASK.to_dict(), "n_notes": N_NOTES, "seed": 0,
           "episodes": 1, "env": {**ENV, "model": model},
           "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(run_dir / WEIGHTS_FILE)}, "checkpoints": {},
           "provenance": {"producer": "chladni train", "sources": [{"path": model, "sha256": sha256_file(model)}]}}
    (run_dir / POLICY_FILE).write_text(json.dumps(doc, indent=2) + "\n")


def _probe() -> np.ndarray:
    return np.random.default_rng(1).uniform(5, 45, (16, 1, 2))


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_version_4_round_trip_restores_the_learner_and_its_spec(tmp_path, algo):
    learner = _trained(algo)
    _save(tmp_path / "run", learner)
    doc = json.loads((tmp_path / "run" / POLICY_FILE).read_text())
    assert doc["version"] == POLICY_VERSION == 4 and doc["algo"] == algo
    # The task is stored once; the rest of the spec in its training block.
    assert "env" not in doc and doc["task"] == TASK.to_dict() and doc["training"] == SPEC.training()
    assert set(doc["config"]) == {f.name for f in dataclasses.fields(learning.ALGORITHMS[algo].config_class)}
    loaded, _ = load_policy(tmp_path / "run")
    assert type(loaded) is type(learner) and loaded.config == learner.config
    folder = RunFolder(tmp_path / "run")
    assert folder.spec == dataclasses.replace(SPEC, algo=algo, config=learning.config_to_dict(learner.config))
    assert np.array_equal(folder.task.start_mm, TASK.start_mm) and folder.task.tolerance_mm == 1.5
    assert np.array_equal(loaded.q_values(_probe()), learner.q_values(_probe()))


@pytest.mark.parametrize(("network", "algo", "extra"), [("auto", "nfq", {}), ("rbf", "nfq", {"rbf_ridge": 0.1}),
                                                         ("mlp", "nfq-mlp", SMALL["nfq-mlp"])])
def test_version_1_nfq_runs_load_as_nfq_or_nfq_mlp(tmp_path, network, algo, extra):
    config = {**V1_NFQ_CONFIG, "network": network, **extra}
    fields = {f.name for f in dataclasses.fields(learning.ALGORITHMS[algo].config_class)}
    kept = {k: v for k, v in config.items() if k in fields}
    learner = _trained(algo, kept)
    _write_v1(tmp_path / "run", "nfq", config, learner)
    loaded, doc = load_policy(tmp_path / "run")
    assert type(loaded) is learning.ALGORITHMS[algo].learner_class and loaded.algo == algo
    assert doc["algo"] == algo and doc["version"] == POLICY_VERSION
    assert loaded.config == learning.config_from_dict(algo, kept) == learner.config
    assert np.array_equal(loaded.q_values(_probe()), learner.q_values(_probe()))
    # The rest of the document as today's: the env of version 1 becomes the training block.
    assert doc["episodes"] == 1 and "env" not in doc and doc["training"]["max_plays"] == 110


def test_version_1_paper_runs_load_unchanged(tmp_path):
    learner = _trained("nfq-paper", V1_PAPER_CONFIG)
    _write_v1(tmp_path / "run", "nfq-paper", V1_PAPER_CONFIG, learner)
    loaded, doc = load_policy(tmp_path / "run")
    assert isinstance(loaded, learning.PaperLearner) and doc["algo"] == "nfq-paper"
    assert loaded.config == learning.PaperConfig()
    assert np.array_equal(loaded.q_values(_probe()), learner.q_values(_probe()))


@pytest.mark.parametrize(("change", "message"), [({"gamma": 0.9}, "gamma=0.9"), ({"network": "cnn"}, "cnn")])
def test_version_1_runs_that_today_cannot_express_are_refused(tmp_path, change, message):
    _write_v1(tmp_path / "run", "nfq", {**V1_NFQ_CONFIG, **change}, _trained("nfq"))
    with pytest.raises(InputError, match=message):
        load_policy(tmp_path / "run")


def test_a_dropped_field_that_never_changed_the_rbf_is_ignored(tmp_path):
    """The rbf branch of version 1 never read the mlp's fields: a run that set one loads as plain nfq."""
    _write_v1(tmp_path / "run", "nfq", {**V1_NFQ_CONFIG, "iterations": 2, "hidden": [8]}, _trained("nfq"))
    loaded, doc = load_policy(tmp_path / "run")
    assert loaded.config == learning.RBFConfig() and "iterations" not in doc["config"]


def test_unknown_versions_and_settings_are_refused(tmp_path):
    learner = _trained("nfq")
    _save(tmp_path / "run", learner)
    path = tmp_path / "run" / POLICY_FILE
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({**doc, "version": 5}))
    with pytest.raises(InputError, match="unsupported policy version 5 .this version reads 1, 2, 3, 4."):
        load_policy(tmp_path / "run")
    path.write_text(json.dumps({**doc, "config": {**doc["config"], "network": "rbf"}}))
    with pytest.raises(InputError, match="corrupt policy description.*network"):
        load_policy(tmp_path / "run")


# ---------------------------------------------------------------------------------------------- the plate model
def _run_with_model(tmp_path, learner=None):
    """A version-4 run folder runs/run trained on models/plate.parquet (any bytes: only the path and sha matter)."""
    model = tmp_path / "models" / "plate.parquet"
    model.parent.mkdir()
    model.write_bytes(b"plate model bytes")
    run = tmp_path / "runs" / "run"
    _save(run, learner or _trained("nfq"), model)
    return run, model


def test_the_model_is_stored_relative_to_the_run_with_its_sha256_and_found_from_anywhere(tmp_path, monkeypatch):
    run, model = _run_with_model(tmp_path)
    stored = json.loads((run / POLICY_FILE).read_text())["model"]
    assert stored == {"path": "../../models/plate.parquet", "absolute": str(model.resolve()),
                      "sha256": sha256_file(model)}
    monkeypatch.chdir(model.parent)                                   # any working directory
    _, doc = load_policy(run)
    assert run_model_path(run, doc) == run / "../../models/plate.parquet"
    assert run_model_path(run, json.loads((run / POLICY_FILE).read_text())) == run / "../../models/plate.parquet"
    # What the evaluation and the report read: the run folder's model, checked.
    assert RunFolder(run).model_path() == run / "../../models/plate.parquet"
    assert RunFolder(run).model_name() == "../../models/plate.parquet"


def test_a_run_moved_away_from_its_model_falls_back_to_the_absolute_path(tmp_path):
    run, model = _run_with_model(tmp_path)
    moved = tmp_path / "elsewhere" / "deeper" / "run"
    moved.parent.mkdir(parents=True)
    run.rename(moved)                                                  # ../../models is elsewhere/models now
    assert run_model_path(moved, load_policy(moved)[1]) == model.resolve()
    model.unlink()
    with pytest.raises(InputError, match=f"which is missing .nor at {model.resolve()}.$"):
        run_model_path(moved, load_policy(moved)[1])


def test_a_missing_or_changed_model_is_named_with_the_run_it_came_from(tmp_path):
    run, model = _run_with_model(tmp_path)
    model.write_bytes(b"other bytes")
    with pytest.raises(InputError, match="names the plate model ../../models/plate.parquet, which has changed "
                                         "since training .sha256 [0-9a-f]{16}... then, [0-9a-f]{16}... now."):
        run_model_path(run, load_policy(run)[1])
    model.unlink()
    with pytest.raises(InputError) as err:
        run_model_path(run, load_policy(run)[1])
    assert str(err.value) == f"{run / POLICY_FILE}: names the plate model ../../models/plate.parquet, which is missing"
    # Loading the policy does not need the model (evaluate --model gives another one).
    assert RunFolder(run).learner.n_notes == N_NOTES and RunFolder(run).model_name() == "../../models/plate.parquet"


def test_version_3_runs_read_as_today_s_with_their_task_once(tmp_path):
    model = tmp_path / "models" / "plate.parquet"
    model.parent.mkdir()
    model.write_bytes(b"plate model bytes")
    learner = _trained("nfq")
    _write_v3(tmp_path / "runs" / "run", learner, model)
    folder = RunFolder(tmp_path / "runs" / "run")
    assert folder.doc["version"] == POLICY_VERSION and "env" not in folder.doc
    assert folder.spec == dataclasses.replace(SPEC, config=learning.config_to_dict(learner.config), max_plays=90,
                                              eval_every=3, model_sha256=sha256_file(model))
    assert folder.model_path() == tmp_path / "runs" / "run" / "../../models/plate.parquet"
    assert np.array_equal(folder.learner.q_values(_probe()), learner.q_values(_probe()))


def test_version_2_runs_keep_the_model_as_typed_relative_to_the_training_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "plate.parquet").write_bytes(b"plate model bytes")
    learner = _trained("nfq")
    _write_v2(tmp_path / "run", learner, "plate.parquet")
    loaded, doc = load_policy(tmp_path / "run")
    assert doc["version"] == POLICY_VERSION and doc["model"]["path"] == "plate.parquet"
    assert np.array_equal(loaded.q_values(_probe()), learner.q_values(_probe()))
    assert run_model_path(tmp_path / "run", doc) == Path("plate.parquet")
    (tmp_path / "plate.parquet").write_bytes(b"changed")           # the provenance's sha256 is checked
    with pytest.raises(InputError, match="has changed since training"):
        run_model_path(tmp_path / "run", doc)
    monkeypatch.chdir(tmp_path / "run")
    with pytest.raises(InputError, match=r"run/policy.json: names the plate model plate.parquet \(relative to the "
                                         r"folder chladni train ran in\), which is missing$"):
        run_model_path(tmp_path / "run", doc)


def test_model_record_relative_to_a_folder_not_yet_made(tmp_path):
    (tmp_path / "plate.parquet").write_bytes(b"x")
    record = model_record(tmp_path / "plate.parquet", tmp_path / "a" / "run", sha256="f" * 64)
    assert record == {"path": "../../plate.parquet", "absolute": str((tmp_path / "plate.parquet").resolve()),
                      "sha256": "f" * 64}


# ---------------------------------------------------------------------------------------------- broken run folders
@pytest.mark.parametrize(("change", "message"), [
    (lambda d: {k: v for k, v in d.items() if k != "training"}, "corrupt policy description (no 'training')"),
    (lambda d: {**d, "training": {"max_plays": 9}}, "corrupt policy description (no 'start_mode')"),
    (lambda d: {**d, "training": "box"}, "corrupt policy description (training is not an object)"),
    (lambda d: {**d, "model": "plate.parquet"}, "corrupt policy description (model is not an object)"),
    (lambda d: {**{k: v for k, v in d.items() if k not in ("training", "model")}, "version": 3},
     "corrupt policy description (no 'env')"),
    (lambda d: {**d, "version": 3, "env": {"target": [[1, 2]]}},
     "corrupt policy description (env has no start, tolerance_mm)"),
    (lambda d: {**d, "version": 3, "env": "plate.parquet"}, "corrupt policy description (env is not an object)"),
    (lambda d: [d], "corrupt policy description (not a JSON object)"),
    (lambda d: {k: v for k, v in d.items() if k != "task"}, "corrupt policy description (no 'task')"),
])
def test_a_corrupt_policy_description_is_one_line_naming_the_file(tmp_path, change, message):
    _save(tmp_path / "run", _trained("nfq"))
    path = tmp_path / "run" / POLICY_FILE
    path.write_text(json.dumps(change(json.loads(path.read_text()))))
    with pytest.raises(InputError) as err:
        load_policy(tmp_path / "run")
    assert str(err.value) == f"{path}: {message}"


@pytest.mark.parametrize("weights", [b"garbage, not a torch file", "truncated", "another algorithm's"])
def test_corrupt_weights_are_one_line_naming_the_file(tmp_path, weights):
    _save(tmp_path / "run", _trained("nfq"))
    pt = tmp_path / "run" / WEIGHTS_FILE
    if weights == "truncated":
        weights = pt.read_bytes()[:200]
    elif weights == "another algorithm's":
        torch.save(_trained("nfq-paper").state_dict(), pt)
        weights = pt.read_bytes()
    pt.write_bytes(weights)
    path = tmp_path / "run" / POLICY_FILE
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({**doc, "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(pt)}}))
    with pytest.raises(InputError) as err:
        load_policy(tmp_path / "run")
    text = str(err.value)
    assert text.startswith(f"{pt}: unreadable policy weights (") and "\n" not in text and len(text) < 400
