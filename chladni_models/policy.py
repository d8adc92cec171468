"""Saving and loading a trained policy: ``RUN_DIR/policy.json`` (config, task, environment) + ``policy.pt``.

``policy.json`` holds everything needed to rebuild the learner without the training data: ``format``,
``version`` (2), ``algo`` (a name of :data:`chladni_models.learning.ALGORITHMS`), ``config`` (the fields of that
algorithm's configuration dataclass), ``task`` (targets, tolerance, plate size, nominal start), ``n_notes``,
``seed``, ``episodes``, ``env`` (the keyword arguments of the training environment, the plate model by path),
``weights`` (file name and sha256 of the torch state dict) and ``provenance``. See docs/learning.md.

Version 1 (written before the learners were split into :mod:`chladni_models.learning`) is still read: its
``algo "nfq"`` with ``config["network"]`` ``"auto"`` or ``"rbf"`` is ``nfq`` today, ``"mlp"`` is ``nfq-mlp``
(the configuration keeps the fields the algorithm has; the weights are the same), ``nfq-paper`` is unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any

import torch

from .errors import InputError
from .fileio import atomic_path, sha256_file
from .learning import ALGORITHMS, Learner, config_from_dict, config_to_dict, make_learner
from .task import Task

__all__ = ["POLICY_FILE", "POLICY_VERSION", "WEIGHTS_FILE", "load_policy", "save_policy"]

logger = logging.getLogger(__name__)

#: The policy's JSON description inside a run folder.
POLICY_FILE = "policy.json"
#: The torch state dict of the policy's networks inside a run folder.
WEIGHTS_FILE = "policy.pt"
#: Version of ``policy.json`` written by :func:`save_policy` (:func:`load_policy` reads 1 and 2).
POLICY_VERSION = 2

# Version 1's "nfq" configuration held the fields of both of today's nfq and nfq-mlp. Of the fields an
# algorithm no longer has, those listed here changed what it did: a version-1 run can be read as that
# algorithm only with this value (the rbf network refused gamma != 0). The others were never read by it.
_V1_DROPPED_REQUIRED = {"nfq": {"gamma": 0.0}}
# Version 1's config["network"] -> today's algorithm.
_V1_NETWORKS = {"auto": "nfq", "rbf": "nfq", "mlp": "nfq-mlp"}


def save_policy(run_dir: str | os.PathLike[str], learner: Learner, *, seed: int, episodes: int,
                env: dict[str, Any], provenance: dict[str, Any], extra: dict[str, Any] | None = None) -> Path:
    """Write the learner's weights and description into ``run_dir`` (atomically); returns the JSON path."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    weights = run_dir / WEIGHTS_FILE
    with atomic_path(weights) as tmp:
        torch.save(learner.state_dict(), tmp)
    doc = {"format": "chladni-nfq-policy", "version": POLICY_VERSION, "algo": learner.algo,
           "config": config_to_dict(learner.config), "task": learner.task.to_dict(), "n_notes": learner.n_notes,
           "seed": int(seed), "episodes": int(episodes), "env": env,
           "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(weights)}, **(extra or {}),
           "provenance": provenance}
    path = run_dir / POLICY_FILE
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    return path


def _version_1_config(path: Path, algo: str, values: dict[str, Any]) -> tuple[str, Any]:
    """Today's algorithm and configuration of a version-1 ``algo`` and ``config``.

    Raises
    ------
    InputError
        An unknown network, or a field the algorithm no longer has set to a value that changed its behaviour.
    """
    if algo != "nfq":
        return algo, config_from_dict(algo, values)
    values = dict(values)
    network = values.pop("network", "auto")
    name = _V1_NETWORKS.get(network)
    if name is None:
        raise InputError(path, f"version-1 policy with unknown network {network!r}")
    known = {f.name for f in dataclasses.fields(ALGORITHMS[name].config_class)}
    dropped = {k: v for k, v in values.items() if k not in known}
    for key, required in _V1_DROPPED_REQUIRED.get(name, {}).items():
        if key in dropped and dropped[key] != required:
            raise InputError(path, f"version-1 policy: {name} has no setting {key} (only {key}={required!r}); "
                                   f"this run has {key}={dropped[key]!r}")
    if dropped:
        logger.debug("%s: version-1 settings %s do not apply to %s", path, ", ".join(sorted(dropped)), name)
    return name, config_from_dict(name, {k: v for k, v in values.items() if k in known})


def load_policy(run_dir: str | os.PathLike[str]) -> tuple[Learner, dict[str, Any]]:
    """The learner saved in ``run_dir`` (weights restored) and its ``policy.json`` document.

    A version-1 document is returned translated to version 2 (``algo`` and ``config`` as today's).

    Raises
    ------
    InputError
        When the folder, its JSON or its weights are missing, corrupt or inconsistent, or a version-1 run
        cannot be expressed with today's algorithms.
    """
    run_dir = Path(run_dir)
    path = run_dir / POLICY_FILE
    if not run_dir.is_dir():
        raise InputError(run_dir, "no such run folder")
    if not path.exists():
        raise InputError(run_dir, f"not a training run (no {POLICY_FILE})")
    try:
        doc = json.loads(path.read_text())
        version = doc.get("version")
        if version == 1:
            algo, config = _version_1_config(path, doc["algo"], doc["config"])
            doc = {**doc, "version": POLICY_VERSION, "algo": algo, "config": config_to_dict(config)}
        elif version == POLICY_VERSION:
            config = config_from_dict(doc["algo"], doc["config"])
        else:
            raise InputError(path, f"unsupported policy version {version!r} (this version reads 1 and "
                                   f"{POLICY_VERSION})")
        task = Task.from_dict(doc["task"])
        n_notes = int(doc["n_notes"])
        weights = run_dir / doc["weights"]["file"]
    except InputError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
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
