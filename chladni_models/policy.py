"""Saving and loading a trained NFQ policy: ``RUN_DIR/policy.json`` (config, task, environment) + ``policy.pt``.

``policy.json`` holds everything needed to rebuild the learner without the training data: ``algo``, ``config``
(the dataclass fields of :class:`chladni_models.nfq.NFQConfig` or :class:`~chladni_models.nfq.PaperConfig`),
``task`` (targets, tolerance, plate size, nominal start), ``n_notes``, ``seed``, ``episodes``, ``env`` (the
keyword arguments of the training environment, the plate model by path), ``weights`` (file name and sha256 of
the torch state dict) and ``provenance``. See docs/learning.md.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch

from .errors import InputError
from .fileio import atomic_path, sha256_file
from .nfq import Learner, Task, config_from_dict, config_to_dict, make_learner

__all__ = ["POLICY_FILE", "WEIGHTS_FILE", "load_policy", "save_policy"]

logger = logging.getLogger(__name__)

#: The policy's JSON description inside a run folder.
POLICY_FILE = "policy.json"
#: The torch state dict of the policy's networks inside a run folder.
WEIGHTS_FILE = "policy.pt"


def save_policy(run_dir: str | os.PathLike[str], learner: Learner, *, seed: int, episodes: int,
                env: dict[str, Any], provenance: dict[str, Any], extra: dict[str, Any] | None = None) -> Path:
    """Write the learner's weights and description into ``run_dir`` (atomically); returns the JSON path."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    weights = run_dir / WEIGHTS_FILE
    with atomic_path(weights) as tmp:
        torch.save(learner.state_dict(), tmp)
    doc = {"format": "chladni-nfq-policy", "version": 1, "algo": learner.algo,
           "config": config_to_dict(learner.config), "task": learner.task.to_dict(), "n_notes": learner.n_notes,
           "seed": int(seed), "episodes": int(episodes), "env": env,
           "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(weights)}, **(extra or {}),
           "provenance": provenance}
    path = run_dir / POLICY_FILE
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    return path


def load_policy(run_dir: str | os.PathLike[str]) -> tuple[Learner, dict[str, Any]]:
    """The learner saved in ``run_dir`` (weights restored) and its ``policy.json`` document.

    Raises
    ------
    InputError
        When the folder, its JSON or its weights are missing, corrupt or inconsistent.
    """
    run_dir = Path(run_dir)
    path = run_dir / POLICY_FILE
    if not run_dir.is_dir():
        raise InputError(run_dir, "no such run folder")
    if not path.exists():
        raise InputError(run_dir, f"not a training run (no {POLICY_FILE})")
    try:
        doc = json.loads(path.read_text())
        config = config_from_dict(doc["algo"], doc["config"])
        task = Task.from_dict(doc["task"])
        n_notes = int(doc["n_notes"])
        weights = run_dir / doc["weights"]["file"]
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"corrupt policy description ({exc})") from None
    if not weights.exists():
        raise InputError(weights, "policy weights missing")
    if sha256_file(weights) != doc["weights"].get("sha256"):
        raise InputError(weights, "policy weights do not match the checksum in policy.json")
    learner = make_learner(task, n_notes, config, int(doc.get("seed", 0)))
    try:
        learner.load_state_dict(torch.load(weights, weights_only=True))
    except (RuntimeError, KeyError, OSError, ValueError) as exc:
        raise InputError(weights, f"unreadable policy weights ({exc})") from None
    return learner, doc
