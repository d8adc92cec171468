"""Write the evaluation report of a training run: one self-contained HTML page, its PNGs and metrics.json.

The page shows the plate's 52 fields as a quiver grid (the paper's Fig. 7), the fit quality against --truth
when given, Q-value maps of one note after 10/50/100/150/200 episodes (Fig. 4a, from the snapshots kept by
chladni train), delta_Q and the greedy 60-play return against episodes (Fig. 4b, 4c), greedy trajectories
after 10/50/200 episodes and of the final policy (Fig. 5), and a table against the random, greedy and DP
controllers (as chladni evaluate). The report ends with the path of index.html.
"""

from __future__ import annotations

import argparse

from ._common import default_of


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="output folder of chladni train")
    parser.add_argument("--model", metavar="PLATE.parquet",
                        help="plate model to show and simulate (default: the one the run was trained on)")
    parser.add_argument("--truth", metavar="PLATE.parquet", help="ground-truth plate: adds the fit quality")
    parser.add_argument("--rollouts", type=int, default=20, help="evaluation rollouts per controller (default: 20)")
    from chladni_models.controllers import DPController

    dp_grid = default_of(DPController, "grid")
    parser.add_argument("--dp-grid", type=int, default=dp_grid, help=f"dp lattice nodes per axis (default: {dp_grid})")
    parser.add_argument("--note", type=int, help="note of the Q maps (default: the policy's first note)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--out", required=True, metavar="REPORT_DIR", help="output folder")


def run(args: argparse.Namespace) -> int:
    from chladni_models.errors import InputError
    from chladni_models.evaluation import evaluate_run
    from chladni_models.policy import load_policy
    from chladni_models.report import write_report

    if args.rollouts < 1:
        raise InputError(None, f"--rollouts must be at least 1, got {args.rollouts}")
    learner, doc = load_policy(args.run_dir)
    model = args.model or doc["env"]["model"]
    if args.note is not None and not 0 <= args.note < learner.n_notes:
        raise InputError(None, f"--note must be 0-{learner.n_notes - 1}, got {args.note}")
    baselines = ["random", "greedy"] + (["dp"] if learner.task.n_particles == 1 else [])
    evaluation = evaluate_run(args.run_dir, model, rollouts=args.rollouts, seed=args.seed, baselines=baselines,
                              dp_grid=args.dp_grid)
    path = write_report(args.run_dir, model, args.out, evaluation.as_dict(), truth_path=args.truth,
                        rollouts=args.rollouts,
                        seed=args.seed, note=args.note)
    print(path.resolve())
    return 0
