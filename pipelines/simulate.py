"""Run a reference controller (random, greedy or dp) on a simulated plate and report how well it does.

Rolls out N independent episodes of the task "bring the particles from --start to --target within
--tolerance-mm" on a plate model (mean displacement plus noise per play, see docs/simulator.md), with the
episode rules of the Gymnasium environment chladni/PlateManipulation-v0. Prints the success rate, the plays
to target of the successful rollouts (median and quartiles), the share of rollouts that lost a particle
over an edge, and the return (summed progress reward, mm) over the first 60 steps; --out writes every
trajectory as a Parquet table. The same command with the same --seed gives the same numbers.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

from ._common import positive_float

COMMAND = "simulate"
ORDER = 60
logger = logging.getLogger(__name__)

#: Columns of the trajectories table written by ``--out``.
TRAJECTORY_COLUMNS = ("rollout", "step", "particle", "x_mm", "y_mm", "note", "reward", "success", "lost")


def _positions(text: str) -> list[tuple[float, float]]:
    """argparse type: ``"x,y[;x,y...]"`` in mm."""
    points = []
    for part in text.replace(" ", "").split(";"):
        if not part:
            continue
        values = part.split(",")
        try:
            x, y = (float(v) for v in values)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected x,y[;x,y...] in mm, got {text!r}") from None
        if not (x == x and y == y) or abs(x) == float("inf") or abs(y) == float("inf"):
            raise argparse.ArgumentTypeError(f"positions must be finite, got {text!r}")
        points.append((x, y))
    if not points:
        raise argparse.ArgumentTypeError(f"expected x,y[;x,y...] in mm, got {text!r}")
    return points


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, metavar="PLATE.parquet", help="plate model to simulate")
    parser.add_argument("--controller", choices=("random", "greedy", "dp"), default="greedy",
                        help="reference controller (default: greedy); dp moves one particle")
    parser.add_argument("--start", type=_positions, required=True, metavar="X,Y[;X,Y...]",
                        help="start position of each particle, mm")
    parser.add_argument("--target", type=_positions, required=True, metavar="X,Y[;X,Y...]",
                        help="target of each particle, mm")
    parser.add_argument("--tolerance-mm", type=positive_float, default=1.5,
                        help="arrival radius, mm (default: 1.5)")
    parser.add_argument("--rollouts", type=int, default=100, help="independent episodes (default: 100)")
    parser.add_argument("--max-steps", type=int, default=300, help="plays per episode at most (default: 300)")
    parser.add_argument("--start-mode", choices=("fixed", "box", "uniform"), default="fixed",
                        help="fixed: start at --start; box: uniform in the box spanned by start and target; "
                             "uniform: anywhere on the plate (default: fixed)")
    parser.add_argument("--noise", choices=("gaussian", "none"), default="gaussian",
                        help="simulated noise (default: gaussian, the model's per-axis std)")
    parser.add_argument("--dp-grid", type=int, default=201, help="dp lattice nodes per axis (default: 201)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--out", metavar="TRAJECTORIES.parquet", help="write every trajectory here")


def summarise(result: Any, max_steps: int) -> dict[str, Any]:
    """Summary figures of a :class:`chladni_models.controllers.RolloutResult`."""
    import numpy as np

    ok = result.steps[result.success]
    returns = result.rewards[:60].sum(0)
    quart = np.percentile(ok, [25, 50, 75]) if ok.size else [None, None, None]
    return {
        "rollouts": int(result.success.size),
        "success_rate": float(result.success.mean()),
        "lost_rate": float(result.lost.mean()),
        "timeout_rate": float((~result.success & ~result.lost).mean()),
        "median_steps": None if quart[1] is None else float(quart[1]),
        "steps_q25": None if quart[0] is None else float(quart[0]),
        "steps_q75": None if quart[2] is None else float(quart[2]),
        "mean_steps": float(ok.mean()) if ok.size else None,
        "return_60": float(returns.mean()),
        "return_60_std": float(returns.std()),
        "max_steps": int(max_steps),
    }


def trajectory_frame(result: Any) -> Any:
    """The trajectories as a long table (:data:`TRAJECTORY_COLUMNS`), one row per rollout, step and particle.

    Row ``step`` holds the positions before play ``step + 1``, the note of that play and its reward; the last
    row of a rollout (its final positions) has ``note = -1`` and ``reward = NaN``.
    """
    import numpy as np
    import pandas as pd

    t_max, _, p, _ = result.positions_mm.shape
    steps = result.steps
    step_idx = np.arange(t_max)[:, None]
    valid = step_idx <= steps[None, :]  # (T+1, B)
    tt, bb = np.nonzero(valid)
    order = np.lexsort((tt, bb))
    tt, bb = tt[order], bb[order]
    xy = result.positions_mm[tt, bb]  # (R, P, 2)
    played = tt < steps[bb]
    note = np.where(played, result.notes[np.minimum(tt, t_max - 2), bb], -1)
    reward = np.where(played, result.rewards[np.minimum(tt, t_max - 2), bb], np.nan)
    return pd.DataFrame({
        "rollout": np.repeat(bb, p).astype(np.int64),
        "step": np.repeat(tt, p).astype(np.int64),
        "particle": np.tile(np.arange(p), tt.size).astype(np.int64),
        "x_mm": xy[..., 0].ravel(),
        "y_mm": xy[..., 1].ravel(),
        "note": np.repeat(note, p).astype(np.int64),
        "reward": np.repeat(reward, p),
        "success": np.repeat(result.success[bb], p),
        "lost": np.repeat(result.lost[bb], p),
    }, columns=list(TRAJECTORY_COLUMNS))


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from chladni_models.controllers import make_controller, rollout
    from chladni_models.errors import InputError
    from chladni_models.fileio import provenance, write_parquet_table
    from chladni_models.plate_model import PlateModel
    from chladni_models.simulator import Simulator, distance_to_target

    from ._common import print_json

    if args.rollouts < 1:
        raise InputError(None, f"--rollouts must be at least 1, got {args.rollouts}")
    if args.max_steps < 1:
        raise InputError(None, f"--max-steps must be at least 1, got {args.max_steps}")
    start = np.asarray(args.start, dtype=float)
    target = np.asarray(args.target, dtype=float)
    if start.shape != target.shape:
        raise InputError(None, f"--start has {len(start)} positions but --target has {len(target)}")
    if args.controller == "dp" and len(target) != 1:
        raise InputError(None, "the dp controller moves one particle: give one --start and one --target")
    if args.controller == "dp" and args.dp_grid < 3:
        raise InputError(None, f"--dp-grid must be at least 3, got {args.dp_grid}")
    model = PlateModel.read(args.model)
    width, height = model.plate_size_mm
    for name, pts in (("--start", start), ("--target", target)):
        if not np.all((pts >= 0) & (pts <= (width, height))):
            raise InputError(None, f"{name} positions must lie on the {width:g}x{height:g} mm plate")

    sim_seed, ctrl_seed, start_seed = np.random.SeedSequence(args.seed).spawn(3)
    simulator = Simulator(model, seed=np.random.default_rng(sim_seed), noise=args.noise)
    t0 = time.perf_counter()
    options = {"grid": args.dp_grid, "progress": True} if args.controller == "dp" else {}
    controller = make_controller(args.controller, model, target, tolerance_mm=args.tolerance_mm, **options)
    setup_s = time.perf_counter() - t0

    b, p = args.rollouts, len(target)
    start_rng = np.random.default_rng(start_seed)
    if args.start_mode == "fixed":
        starts = np.broadcast_to(start, (b, p, 2)).copy()
    else:
        lo = np.minimum(start, target) if args.start_mode == "box" else np.zeros((p, 2))
        hi = np.maximum(start, target) if args.start_mode == "box" else np.broadcast_to([width, height], (p, 2))
        starts = start_rng.uniform(lo, hi, size=(b, p, 2))
        for _ in range(100):  # redraw starts that are already at the targets, as the environment does
            done = np.all(distance_to_target(starts, target) <= args.tolerance_mm, axis=-1)
            if not done.any():
                break
            starts[done] = start_rng.uniform(lo, hi, size=(int(done.sum()), p, 2))
    t0 = time.perf_counter()
    result = rollout(simulator, controller, starts, target, args.tolerance_mm, args.max_steps,
                     rng=np.random.default_rng(ctrl_seed), progress=True)
    rollout_s = time.perf_counter() - t0
    summary = summarise(result, args.max_steps)
    parameters = {"model": str(args.model), "controller": args.controller, "start_mm": start.tolist(),
                  "target_mm": target.tolist(), "tolerance_mm": args.tolerance_mm, "rollouts": b,
                  "max_steps": args.max_steps, "start_mode": args.start_mode, "noise": args.noise,
                  "seed": args.seed}
    if args.controller == "dp":
        parameters["dp_grid"] = args.dp_grid
        summary["dp_expected_steps_at_start"] = float(controller.value_at(start[0]))
        summary["dp_iterations"] = int(controller.iterations)
    summary["controller_setup_s"] = round(setup_s, 3)
    summary["rollout_s"] = round(rollout_s, 3)

    if args.out:
        frame = trajectory_frame(result)
        meta = {"table": "trajectories", "columns": list(TRAJECTORY_COLUMNS), "summary": summary,
                "parameters": parameters,
                "provenance": provenance("chladni simulate", parameters, [args.model], [model.provenance])}
        write_parquet_table(frame, args.out, meta)
        logger.info("wrote %d trajectory rows to %s", len(frame), args.out)

    if args.json:
        print_json({**parameters, **summary})
    else:
        def fmt(v: Any) -> str:
            return "-" if v is None else f"{v:g}"

        print(f"{args.controller} on {args.model}: {b} rollouts, success {summary['success_rate']:.1%}, "
              f"lost {summary['lost_rate']:.1%}, timed out {summary['timeout_rate']:.1%}")
        print(f"steps to target: median {fmt(summary['median_steps'])} (quartiles {fmt(summary['steps_q25'])}"
              f"-{fmt(summary['steps_q75'])}); return over the first 60 steps {summary['return_60']:.2f} mm "
              f"(std {summary['return_60_std']:.2f})")
        if args.controller == "dp":
            print(f"dp: expected plays from the start {summary['dp_expected_steps_at_start']:.1f} "
                  f"({args.dp_grid}x{args.dp_grid} lattice, solved in {setup_s:.1f} s)")
    return 0
