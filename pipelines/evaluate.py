"""Evaluate a trained policy (chladni train) by greedy rollouts, beside the model-based reference controllers.

Rolls the policy in RUN_DIR out --rollouts times from the task's start on a simulation of --model (the
learner again sees only the environment), and the random, greedy and DP controllers (which know the model) on
the same task. Prints success rate, plays to target (median and quartiles) and the return over the first 60
plays; --json prints them as JSON (keys success_rate, median_steps, return_60, ... at the top level for the
policy, and under "baselines" for the controllers), --out writes that JSON to a file. Same seed, same JSON.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

COMMAND = "evaluate"
ORDER = 75
logger = logging.getLogger(__name__)

#: Reference controllers evaluated by default.
BASELINES = ("random", "greedy", "dp")


def _baselines(text: str) -> list[str]:
    names = [n for n in text.replace(" ", "").split(",") if n]
    if names == ["none"]:
        return []
    bad = [n for n in names if n not in BASELINES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown controller(s) {', '.join(bad)}; choose from "
                                         f"{', '.join(BASELINES)} or none")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="output folder of chladni train")
    parser.add_argument("--model", required=True, metavar="PLATE.parquet", help="plate model to simulate")
    parser.add_argument("--rollouts", type=int, default=100, help="rollouts per controller (default: 100)")
    parser.add_argument("--max-steps", type=int, default=300, help="plays per rollout at most (default: 300)")
    parser.add_argument("--baselines", type=_baselines, default=list(BASELINES), metavar="NAMES",
                        help="reference controllers, comma-separated, or none (default: random,greedy,dp; "
                             "dp only for one particle)")
    parser.add_argument("--dp-grid", type=int, default=201, help="dp lattice nodes per axis (default: 201)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--out", metavar="EVALUATION.json", help="also write the JSON figures to this file")


def evaluate_run(run_dir: str, model_path: str, rollouts: int, max_steps: int, seed: int,
                 baselines: list[str], dp_grid: int = 201, progress: bool = False) -> dict[str, Any]:
    """The evaluation document of ``run_dir`` (see the module docstring); deterministic for a seed."""
    import gymnasium
    import numpy as np
    import torch

    import chladni_models.envs  # noqa: F401  (registers the environment)
    from chladni_models.controllers import make_controller, rollout
    from chladni_models.nfq import evaluate
    from chladni_models.plate_model import PlateModel
    from chladni_models.policy import load_policy
    from chladni_models.simulator import Simulator

    from .simulate import summarise

    torch.set_num_threads(1)
    learner, doc = load_policy(run_dir)
    model = PlateModel.read(model_path)
    env_doc = doc["env"]
    start = np.asarray(env_doc["start"], float)
    target = np.asarray(env_doc["target"], float)
    tolerance = float(env_doc["tolerance_mm"])
    if model.n_notes != learner.n_notes:
        from chladni_models.errors import InputError

        raise InputError(model_path, f"has {model.n_notes} notes but the policy plays {learner.n_notes}")
    env = gymnasium.make("chladni/PlateManipulation-v0", model=model, start=start.tolist(), target=target.tolist(),
                         tolerance_mm=tolerance, max_steps=max_steps, start_mode="fixed")
    result = evaluate(env, lambda xy: learner.act(xy, explore=False), learner.task, rollouts, max_steps, seed)
    out: dict[str, Any] = {"algo": doc["algo"], "episodes": doc["episodes"], "train_seed": doc["seed"],
                           "start_mm": start.tolist(), "target_mm": target.tolist(), "tolerance_mm": tolerance,
                           "max_steps": max_steps, "seed": seed, **result.summary(), "baselines": {}}
    for k, name in enumerate(baselines):
        if name == "dp" and len(target) != 1:
            logger.warning("dp moves one particle: skipped for %d particles", len(target))
            continue
        options = {"grid": dp_grid} if name == "dp" else {}
        controller = make_controller(name, model, target, tolerance_mm=tolerance, **options)
        sim_seed, ctrl_seed = np.random.SeedSequence([seed, k]).spawn(2)
        simulator = Simulator(model, seed=np.random.default_rng(sim_seed))
        res = rollout(simulator, controller, np.broadcast_to(start, (rollouts, *start.shape)).copy(), target,
                      tolerance, max_steps, rng=np.random.default_rng(ctrl_seed), progress=progress)
        summary = summarise(res, max_steps)
        out["baselines"][name] = summary
    dp = out["baselines"].get("dp")
    if dp and dp.get("median_steps") and out["median_steps"] == out["median_steps"]:
        out["median_steps_over_dp"] = out["median_steps"] / dp["median_steps"]
    return out


def run(args: argparse.Namespace) -> int:
    import json

    from chladni_models.errors import InputError
    from chladni_models.fileio import atomic_path, json_safe

    from ._common import print_json

    if args.rollouts < 1:
        raise InputError(None, f"--rollouts must be at least 1, got {args.rollouts}")
    if args.max_steps < 1:
        raise InputError(None, f"--max-steps must be at least 1, got {args.max_steps}")
    doc = evaluate_run(args.run_dir, args.model, args.rollouts, args.max_steps, args.seed, args.baselines,
                       args.dp_grid, progress=True)
    if args.out:
        with atomic_path(args.out) as tmp:
            tmp.write_text(json.dumps(json_safe(doc), indent=2) + "\n")
    if args.json:
        print_json(doc)
        return 0
    rows = [("policy (" + doc["algo"] + ")", doc), *doc["baselines"].items()]
    print(f"{args.run_dir}: {doc['rollouts']} rollouts of at most {doc['max_steps']} plays, start "
          f"{doc['start_mm']} -> target {doc['target_mm']} mm, tolerance {doc['tolerance_mm']} mm")
    for name, s in rows:
        steps = ("-" if s["median_steps"] is None or s["median_steps"] != s["median_steps"]
                 else f"{s['median_steps']:.0f} ({s['steps_q25']:.0f}-{s['steps_q75']:.0f})")
        print(f"  {name:<18} success {s['success_rate']:6.1%}  plays {steps:<14} return_60 {s['return_60']:6.2f} mm")
    return 0
