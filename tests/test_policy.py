"""Policy files (chladni_models.policy): version 2 round trips, and version-1 run folders as the code before the
learners were split wrote them (``algo "nfq"`` with ``config["network"]``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from chladni_models import learning
from chladni_models.errors import InputError
from chladni_models.fileio import sha256_file
from chladni_models.policy import POLICY_FILE, POLICY_VERSION, WEIGHTS_FILE, load_policy, save_policy
from chladni_models.task import Task, progress_reward

torch.set_num_threads(1)

TASK = Task(np.array([[30.0, 25.0]]), 1.5, (50.0, 50.0), np.array([[10.0, 25.0]]))
N_NOTES = 4
SMALL = {"nfq": {}, "nfq-mlp": {"hidden": [8, 8], "iterations": 1, "steps_per_iteration": 5, "batch_size": 32},
         "nfq-paper": {"lm_iterations": 3}}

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


def _probe() -> np.ndarray:
    return np.random.default_rng(1).uniform(5, 45, (16, 1, 2))


@pytest.mark.parametrize("algo", list(learning.ALGORITHMS))
def test_version_2_round_trip_restores_the_learner(tmp_path, algo):
    learner = _trained(algo)
    save_policy(tmp_path / "run", learner, seed=0, episodes=1, env={}, provenance={})
    doc = json.loads((tmp_path / "run" / POLICY_FILE).read_text())
    assert doc["version"] == POLICY_VERSION == 2 and doc["algo"] == algo
    assert set(doc["config"]) == set(learning.ALGORITHMS[algo].config_class.__dataclass_fields__)
    loaded, _ = load_policy(tmp_path / "run")
    assert type(loaded) is type(learner) and loaded.config == learner.config
    assert np.array_equal(loaded.q_values(_probe()), learner.q_values(_probe()))


@pytest.mark.parametrize(("network", "algo", "extra"), [("auto", "nfq", {}), ("rbf", "nfq", {"rbf_ridge": 0.1}),
                                                         ("mlp", "nfq-mlp", SMALL["nfq-mlp"])])
def test_version_1_nfq_runs_load_as_nfq_or_nfq_mlp(tmp_path, network, algo, extra):
    config = {**V1_NFQ_CONFIG, "network": network, **extra}
    kept = {k: v for k, v in config.items() if k in learning.ALGORITHMS[algo].config_class.__dataclass_fields__}
    learner = _trained(algo, kept)
    _write_v1(tmp_path / "run", "nfq", config, learner)
    loaded, doc = load_policy(tmp_path / "run")
    assert type(loaded) is learning.ALGORITHMS[algo].learner_class and loaded.algo == algo
    assert doc["algo"] == algo and doc["version"] == POLICY_VERSION
    assert loaded.config == learning.config_from_dict(algo, kept) == learner.config
    assert np.array_equal(loaded.q_values(_probe()), learner.q_values(_probe()))
    # The rest of the document is as it was (the evaluation reads env, the report algo and episodes).
    assert doc["env"]["start"] == [[10.0, 25.0]] and doc["episodes"] == 1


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
    save_policy(tmp_path / "run", learner, seed=0, episodes=1, env={}, provenance={})
    path = tmp_path / "run" / POLICY_FILE
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({**doc, "version": 3}))
    with pytest.raises(InputError, match="unsupported policy version 3"):
        load_policy(tmp_path / "run")
    path.write_text(json.dumps({**doc, "config": {**doc["config"], "network": "rbf"}}))
    with pytest.raises(InputError, match="corrupt policy description.*network"):
        load_policy(tmp_path / "run")
