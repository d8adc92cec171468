"""Run a reference controller (random, greedy or dp) on a simulated plate and report how well it does.

Rolls out N independent episodes of the task "bring the particles from --start to --target within
--tolerance-mm" on a plate model (mean displacement plus noise per play, see docs/simulator.md), with the
episode rules of the Gymnasium environment chladni/PlateManipulation-v0. Prints the success rate, the plays
to target of the successful rollouts (median and quartiles), the share of rollouts that lost a particle
over an edge, and the return (summed progress reward, mm) over the first 60 plays; --out writes every
trajectory as a Parquet table. The same command with the same --seed gives the same numbers.
"""

from __future__ import annotations

import argparse
import logging

from ._common import add_task_arguments, check_minimums, random_seed, show_progress

logger = logging.getLogger(__name__)

def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.core.task import EVAL_MAX_PLAYS, START_MODES
    from chladni_models.runs.evaluation import EVALUATION_ROLLOUTS
    from chladni_models.simulation.controllers import CONTROLLERS
    from chladni_models.simulation.dp import DP_GRID

    add_task_arguments(parser)
    parser.add_argument("--controller", choices=CONTROLLERS, default="greedy",
                        help="reference controller (default: greedy); dp moves one particle")
    rollouts = EVALUATION_ROLLOUTS  # one default for "rollouts", that of chladni evaluate
    parser.add_argument("--rollouts", type=int, default=rollouts, help=f"independent episodes (default: {rollouts})")
    parser.add_argument("--max-plays", type=int, default=EVAL_MAX_PLAYS,
                        help=f"plays per episode at most (default: {EVAL_MAX_PLAYS})")
    parser.add_argument("--start-mode", choices=START_MODES, default="fixed",
                        help="fixed: start at --start; box: uniform in the box spanned by start and target; "
                             "uniform: anywhere on the plate (default: fixed)")
    parser.add_argument("--noise", choices=("gaussian", "none"), default="gaussian",
                        help="simulated noise (default: gaussian, the model's per-axis std)")
    dp_grid = DP_GRID
    parser.add_argument("--dp-grid", type=int, default=dp_grid, help=f"dp lattice nodes per axis (default: {dp_grid})")
    parser.add_argument("--seed", type=random_seed, default=0, help="random seed (default: 0)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--out", metavar="TRAJECTORIES.parquet", help="write every trajectory here")


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_file, provenance, write_parquet_table
    from chladni_models.core.tables import TRAJECTORIES, table_metadata
    from chladni_models.core.task import Task, draw_starts
    from chladni_models.plates.model import PlateModel
    from chladni_models.simulation.controllers import make_controller
    from chladni_models.simulation.rollout import rollout
    from chladni_models.simulation.simulator import Simulator

    from ._common import print_json

    check_minimums(("--rollouts", args.rollouts, 1), ("--max-plays", args.max_plays, 1))
    start = np.asarray(args.start, dtype=float)
    target = np.asarray(args.target, dtype=float)
    if start.shape != target.shape:
        raise InputError(None, f"--start has {len(start)} positions but --target has {len(target)}")
    if args.controller == "dp" and len(target) != 1:
        raise InputError(None, "the dp controller moves one particle: give one --start and one --target")
    if args.controller == "dp" and args.dp_grid < 3:
        raise InputError(None, f"--dp-grid must be at least 3, got {args.dp_grid}")
    if args.out:
        check_output_file(args.out)
    model = PlateModel.read(args.model)
    try:
        Task(target, args.tolerance_mm, model.plate_size_mm, start).check()
    except ValueError as exc:
        raise InputError(None, f"--start/--target: {exc}") from None

    sim_seed, ctrl_seed, start_seed = np.random.SeedSequence(args.seed).spawn(3)
    simulator = Simulator(model, seed=np.random.default_rng(sim_seed), noise=args.noise)
    t0 = time.perf_counter()
    options = {"grid": args.dp_grid, "progress": True} if args.controller == "dp" else {}
    controller = make_controller(args.controller, model, target, tolerance_mm=args.tolerance_mm, **options)
    setup_s = time.perf_counter() - t0

    b = args.rollouts
    starts = draw_starts(np.random.default_rng(start_seed), args.start_mode, start, target, args.tolerance_mm,
                         model.plate_size_mm, n=b)
    t0 = time.perf_counter()
    result = rollout(simulator, controller, starts, target, args.tolerance_mm, args.max_plays,
                     rng=np.random.default_rng(ctrl_seed), progress=show_progress(args))
    rollout_s = time.perf_counter() - t0
    summary = result.summary().as_dict()
    parameters = {"model": str(args.model), "controller": args.controller, "start_mm": start.tolist(),
                  "target_mm": target.tolist(), "tolerance_mm": args.tolerance_mm, "rollouts": b,
                  "max_plays": args.max_plays, "start_mode": args.start_mode, "noise": args.noise,
                  "seed": args.seed}
    if args.controller == "dp":
        parameters["dp_grid"] = args.dp_grid
        summary["dp_expected_plays_at_start"] = float(controller.value_at(start[0]))
        summary["dp_iterations"] = int(controller.iterations)
    summary["controller_setup_s"] = round(setup_s, 3)
    summary["rollout_s"] = round(rollout_s, 3)

    if args.out:
        frame = result.to_frame()
        meta = table_metadata(TRAJECTORIES, summary=summary, parameters=parameters,
                              provenance=provenance("chladni simulate", parameters, [args.model], [model.provenance]))
        write_parquet_table(frame, args.out, meta)
        logger.info("wrote %d trajectory rows to %s", len(frame), args.out)

    if args.json:
        print_json({**parameters, **summary})
    else:
        def fmt(v: float) -> str:
            return "-" if not np.isfinite(v) else f"{v:g}"

        print(f"{args.controller} on {args.model}: {b} rollouts, success {summary['success_rate']:.1%}, "
              f"lost {summary['lost_rate']:.1%}, timed out {summary['timeout_rate']:.1%}")
        print(f"plays to target: median {fmt(summary['median_plays'])} (quartiles {fmt(summary['plays_q25'])}"
              f"-{fmt(summary['plays_q75'])}); return over the first 60 plays {summary['return_60']:.2f} mm "
              f"(std {summary['return_60_std']:.2f})")
        if args.controller == "dp":
            print(f"dp: expected plays from the start {summary['dp_expected_plays_at_start']:.1f} "
                  f"({args.dp_grid}x{args.dp_grid} lattice, solved in {setup_s:.1f} s)")
    return 0
