"""Evaluate a trained policy (chladni train) by greedy rollouts, beside the model-based reference controllers.

Rolls the policy in RUN_DIR out --rollouts times from the task's start on a simulation of --model (the
learner again sees only the environment), and the random, greedy and DP controllers (which know the model) on
the same task. Prints success rate (with its 95 % Wilson interval), plays to target (median and quartiles) and
the return over the first 60 plays; --json prints them as JSON (keys success_rate, success_rate_ci95,
median_plays, return_60, ... at the top level for the policy, and under "baselines" for the controllers), --out
writes that JSON to a file (chladni report --evaluation shows it, chladni export turns it into CSV). On a
terminal a status line names the policy or controller being rolled out. Same seed, same JSON.
"""

from __future__ import annotations

import argparse
import logging

from ._common import check_minimums, random_seed, show_progress

logger = logging.getLogger(__name__)


def _baselines(text: str) -> list[str]:
    from chladni_models.runs.evaluation import BASELINES

    names = [n for n in text.replace(" ", "").split(",") if n]
    if names == ["none"]:
        return []
    bad = [n for n in names if n not in BASELINES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown controller(s) {', '.join(bad)}; choose from "
                                         f"{', '.join(BASELINES)} or none")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.core.task import EVAL_MAX_PLAYS
    from chladni_models.runs.evaluation import BASELINES, EVALUATION_ROLLOUTS, EVALUATION_SEED
    from chladni_models.simulation.dp import DP_GRID

    rollouts, max_plays, seed, dp_grid = EVALUATION_ROLLOUTS, EVAL_MAX_PLAYS, EVALUATION_SEED, DP_GRID
    baselines = ",".join(BASELINES)
    parser.add_argument("run_dir", metavar="RUN_DIR", help="output folder of chladni train")
    parser.add_argument("--model", required=True, metavar="PLATE.parquet", help="plate model to simulate")
    parser.add_argument("--rollouts", type=int, default=rollouts,
                        help=f"rollouts per controller (default: {rollouts})")
    parser.add_argument("--max-plays", type=int, default=max_plays,
                        help=f"plays per rollout at most (default: {max_plays})")
    parser.add_argument("--baselines", type=_baselines, default=baselines.split(","), metavar="NAMES",
                        help=f"reference controllers, comma-separated, or none (default: {baselines}; "
                             "dp only for one particle)")
    parser.add_argument("--dp-grid", type=int, default=dp_grid, help=f"dp lattice nodes per axis (default: {dp_grid})")
    parser.add_argument("--seed", type=random_seed, default=seed, help=f"random seed (default: {seed})")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--out", metavar="EVALUATION.json", help="also write the JSON figures to this file")


def run(args: argparse.Namespace) -> int:
    import math

    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_file
    from chladni_models.runs.training import evaluate_into

    from ._common import print_json

    check_minimums(("--rollouts", args.rollouts, 1), ("--max-plays", args.max_plays, 1))
    if args.dp_grid < 3:
        raise InputError(None, f"--dp-grid must be at least 3, got {args.dp_grid}")
    if args.out:
        check_output_file(args.out)  # before the rollouts: a folder or an unwritable place is refused at once
    evaluation = evaluate_into(args.run_dir, args.model, args.out, rollouts=args.rollouts, max_plays=args.max_plays,
                               seed=args.seed, baselines=args.baselines, dp_grid=args.dp_grid,
                               progress=show_progress(args))
    doc = evaluation.as_dict()
    if args.json:
        print_json(doc)
        return 0
    rows = [("policy (" + evaluation.algo + ")", doc), *doc["baselines"].items()]
    print(f"{args.run_dir}: {evaluation.policy.rollouts} rollouts of at most {evaluation.max_plays} plays, start "
          f"{doc['start_mm']} -> target {doc['target_mm']} mm, tolerance {evaluation.tolerance_mm} mm")
    for name, s in rows:
        plays = ("-" if not math.isfinite(s["median_plays"])
                 else f"{s['median_plays']:.0f} ({s['plays_q25']:.0f}-{s['plays_q75']:.0f})")
        low, high = s["success_rate_ci95"]
        success = f"{s['success_rate']:6.1%} (95 % CI {low:.0%}-{high:.0%})"
        print(f"  {name:<18} success {success:<26} plays {plays:<14} return_60 {s['return_60']:6.2f} mm")
    return 0
