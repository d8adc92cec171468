"""Write the report of a training run: one self-contained HTML page, its PNG figures and metrics.json.

The page opens with what was learnt and how good it is (success rate with its 95 % interval, plays to the
target, the ratio to the DP optimum) and warns when training diverged; then the policy against the random,
greedy and DP controllers, delta_Q and the 60-play return during training (the paper's Fig. 4b, 4c) with the
controllers drawn in, greedy trajectories after 10/50/200 episodes and of the final policy beside the greedy
and DP controllers (Fig. 5), Q-value maps of one note after 10/50/100/150/200 episodes (Fig. 4a, from the
snapshots kept by chladni train), the DP optimum's expected plays over the plate, the plate's fields (Fig. 7),
the fit against --truth, and the provenance of everything shown. See docs/report.md.

The numbers are those of chladni evaluate: --evaluation shows its JSON (checked to be of this run); without
it the report evaluates with chladni evaluate's defaults, which --rollouts, --max-plays, --dp-grid and --seed
change. Beside --evaluation, whose file says how it was made, --rollouts and --max-plays are refused, and
--seed and --dp-grid where they differ from the file's. Every input is checked before anything is written;
REPORT_DIR is built aside and swapped in complete (an existing one only with --force). Prints the path of
index.html; on a terminal a status line names each step.
"""

from __future__ import annotations

import argparse
import shlex

from ._common import check_minimums, random_seed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.core.task import EVAL_MAX_PLAYS
    from chladni_models.runs.evaluation import EVALUATION_ROLLOUTS, EVALUATION_SEED
    from chladni_models.simulation.dp import DP_GRID

    rollouts, max_plays, seed, dp_grid = EVALUATION_ROLLOUTS, EVAL_MAX_PLAYS, EVALUATION_SEED, DP_GRID
    parser.add_argument("run_dir", metavar="RUN_DIR", help="output folder of chladni train")
    parser.add_argument("--model", metavar="PLATE.parquet",
                        help="plate model to show and simulate (default: the one the run was trained on)")
    parser.add_argument("--truth", metavar="PLATE.parquet", help="ground-truth plate: adds the fit quality")
    parser.add_argument("--evaluation", metavar="EVALUATION.json",
                        help="the evaluation to show (chladni evaluate --out); default: evaluate here")
    parser.add_argument("--rollouts", type=int, metavar="N",
                        help=f"without --evaluation: rollouts per controller (default: {rollouts}, as evaluate)")
    parser.add_argument("--max-plays", type=int, metavar="N",
                        help=f"without --evaluation: plays per rollout at most (default: {max_plays})")
    parser.add_argument("--dp-grid", type=int, metavar="N",
                        help=f"dp lattice nodes per axis (default: the evaluation's, else {dp_grid})")
    parser.add_argument("--note", metavar="NOTE",
                        help="note of the Q maps, by name (D8) or index (default: the note the final policy plays "
                             "at the start)")
    parser.add_argument("--seed", type=random_seed,
                        help=f"seed of the evaluation and of the trajectories drawn (default: the evaluation's, "
                             f"else {seed})")
    parser.add_argument("--force", action="store_true", help="replace an existing REPORT_DIR (once the new one is "
                                                             "complete)")
    parser.add_argument("--out", required=True, metavar="REPORT_DIR", help="output folder")


def _command(args: argparse.Namespace) -> str:
    """The command line of this report, as a user would type it (for the page's provenance)."""
    words = ["chladni", "report", args.run_dir]
    for option in ("model", "truth", "evaluation", "rollouts", "max_plays", "dp_grid", "note", "seed"):
        value = getattr(args, option)
        if value is not None:
            words += [f"--{option.replace('_', '-')}", str(value)]
    if args.force:
        words.append("--force")
    return shlex.join([*words, "--out", args.out])


def run(args: argparse.Namespace) -> int:
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_folder
    from chladni_models.report import write_report
    from chladni_models.runs.evaluation import read_evaluation

    check_output_folder(args.out, force=args.force)
    check_minimums(("--rollouts", args.rollouts, 1), ("--max-plays", args.max_plays, 1), ("--dp-grid", args.dp_grid, 3))
    common = {"model": args.model, "truth": args.truth, "note": args.note, "dp_grid": args.dp_grid,
              "force": args.force, "progress": True, "command": _command(args)}
    if args.evaluation is None:
        options = {k: getattr(args, k) for k in ("rollouts", "max_plays", "seed") if getattr(args, k) is not None}
        path = write_report(args.run_dir, args.out, evaluate_options=options, **common)
    else:
        # The evaluation file says how it was made: options that would describe another evaluation are refused.
        evaluation = read_evaluation(args.evaluation)
        for option in ("rollouts", "max_plays"):
            if getattr(args, option) is not None:
                raise InputError(None, f"--{option.replace('_', '-')} is for the report's own evaluation; "
                                       f"{args.evaluation} was made with {option} {evaluation[option]}")
        for option in ("seed", "dp_grid"):
            mine, theirs = getattr(args, option), evaluation.get(option)
            if mine is not None and theirs is not None and mine != theirs:
                raise InputError(None, f"--{option.replace('_', '-')} {mine} differs from the {option} {theirs} of "
                                       f"{args.evaluation}; leave it out to use that")
        path = write_report(args.run_dir, args.out, evaluation=args.evaluation, seed=args.seed, **common)
    print(path.resolve())
    return 0
