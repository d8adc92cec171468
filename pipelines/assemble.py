"""Assemble many particles into a shape on a simulated plate, and write the run with its report page.

Starts --particles particles uniformly over the inner 80 % of the plate (or at the points of --start CSV),
places --shape (a built-in shape, a PNG mask or a CSV of x_mm,y_mm points; --size-mm its larger side) wherever
and at whatever rotation fits them best, and lets --controller choose each of --plays plays on the simulated
plate (mean displacement plus noise per play): acoshape is the published method (Kopitca, Latifi and Zhou 2021),
planner the project's lookahead planner (docs/assembly.md). Writes into the folder --out (built aside, swapped in
complete; an existing one only with --force): trajectories.parquet, cost.csv, summary.json, configurations.png,
cost.png, animation.gif and index.html. Prints the final RMS distance to the aligned targets, the plays until it
first fell to 1 mm and the path of the page. The same --seed gives the same run, and both controllers the same
start and plate noise.

With --rig RIG.json the plays go to that rig (docs/rig.md: the virtual rig, or a camera and a signal output)
instead of the simulator: the rig places the particles at the start (a real rig homes them with greedy on
--model, or asks the operator), the controller plans on --model and sees the tracked positions after each play,
a particle the tracker loses leaves the shape, and the session is recorded into --session (a recording that
`chladni fit-video` refits the plate from). --plays is then at most the rig's safety.max_plays_per_episode.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import shlex

from ._common import check_minimums, disk_size, positive_float, random_seed, show_progress

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.assembly import ASSEMBLY_CONTROLLERS, ASSEMBLY_MAX_PLAYS, BUILTIN_SHAPES, DEFAULT_SIZE_MM
    from chladni_models.assembly.report import ANIMATION_FRAMES

    parser.add_argument("--model", required=True, metavar="PLATE.parquet", help="plate model to simulate")
    parser.add_argument("--shape", required=True, metavar="SHAPE",
                        help=f"a built-in shape ({', '.join(BUILTIN_SHAPES)}), a PNG mask (nonzero inside) or a "
                             "CSV of x_mm,y_mm points")
    parser.add_argument("--particles", type=int, metavar="N",
                        help="number of particles (default: the rows of --start; needed without it)")
    parser.add_argument("--start", metavar="START.csv",
                        help="start positions, a CSV with columns x_mm,y_mm (default: uniform over the inner 80 %% "
                             "of the plate, drawn from --seed)")
    parser.add_argument("--plays", type=int, default=None, metavar="MAX",
                        help=f"plays of the run (default: {ASSEMBLY_MAX_PLAYS}; on a rig its "
                             "safety.max_plays_per_episode)")
    parser.add_argument("--controller", choices=ASSEMBLY_CONTROLLERS, default="planner",
                        help="acoshape: the published method; planner: the project's planner (default: planner)")
    parser.add_argument("--size-mm", type=positive_float, default=DEFAULT_SIZE_MM,
                        help=f"larger side of the shape on the plate, mm (default: {DEFAULT_SIZE_MM:g})")
    parser.add_argument("--noise", choices=("gaussian", "none"), default="gaussian",
                        help="simulated noise (default: gaussian, the model's per-axis std)")
    parser.add_argument("--rig", metavar="RIG.json",
                        help="play on this rig instead of simulating --model (docs/rig.md); the controller still "
                             "plans on --model")
    parser.add_argument("--session", default=None, metavar="SESSION_DIR",
                        help="with --rig: record the session into this new folder (default: "
                             "rig-sessions/assemble-<UTC time>)")
    parser.add_argument("--stop-on-mismatch", action="store_true",
                        help="stop the session when the plate does not behave like --model (docs/rig.md, \"Is the "
                             "plate the model?\"); without it, one warning line and model_check in the summary")
    parser.add_argument("--compare", action="store_true",
                        help="also run the other controller on the same start and plate noise (the same --seed), "
                             "into OUT/compare, and show the two side by side (simulated runs only)")
    parser.add_argument("--seed", type=random_seed, default=0, help="random seed (default: 0)")
    parser.add_argument("--frames", type=int, default=ANIMATION_FRAMES,
                        help=f"frames of the animation at most (default: {ANIMATION_FRAMES})")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out folder (once the new one is complete)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--out", required=True, metavar="RUN", help="output folder")


def _shape(text: str):
    """The --shape value as target_points takes it; a one-line error for a name that is neither."""
    from pathlib import Path

    from chladni_models.assembly import BUILTIN_SHAPES
    from chladni_models.core.errors import InputError

    if text in BUILTIN_SHAPES:
        return text
    path = Path(text)
    if path.suffix.lower() not in (".png", ".csv", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        raise InputError(None, f"--shape {text!r}: not a built-in shape ({', '.join(BUILTIN_SHAPES)}) nor a PNG "
                               "or CSV file")
    if path.is_dir():
        raise InputError(path, "is a folder, expected a PNG mask or a CSV of points")
    if not path.is_file():
        raise InputError(path, "no such shape file")
    return path


def _command(args: argparse.Namespace) -> str:
    words = ["chladni", "assemble", "--model", args.model, "--shape", args.shape]
    for option in ("particles", "start", "plays", "controller", "size_mm", "noise", "rig", "session", "seed",
                   "frames"):
        value = getattr(args, option)
        if value is not None:
            words += [f"--{option.replace('_', '-')}", str(value)]
    if args.compare:
        words.append("--compare")
    return shlex.join([*words, "--out", args.out])


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from chladni_models.assembly import (
        ASSEMBLY_CONTROLLERS,
        ASSEMBLY_MAX_PARTICLES,
        ASSEMBLY_MAX_PLAYS,
        assembly_summary,
        check_assembly,
        read_points_csv,
        run_assembly,
        target_points,
    )
    from chladni_models.assembly.report import write_assembly_outputs
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import atomic_folder, check_output_folder
    from chladni_models.core.notes import check_same_notes
    from chladni_models.plates.model import PlateModel
    from chladni_models.recordings.folder import DEFAULT_PARTICLE_DIAMETER_MM

    from ._common import print_json

    check_minimums(("--plays", args.plays, 1), ("--particles", args.particles, 2), ("--frames", args.frames, 2))
    out = check_output_folder(args.out, force=args.force)
    config = session = None
    if args.compare and args.rig is not None:
        raise InputError(None, "--compare replays the same start and plate noise, which a rig cannot: simulate")
    if args.rig is not None:
        from chladni_models.rig import read_rig_config

        from ._common import rig_play_limit, rig_session

        config = read_rig_config(args.rig)
        args.plays = rig_play_limit(config, "--plays", args.plays)
        session = rig_session(args.session, "assemble")
    elif args.session is not None:
        raise InputError(None, "--session records a rig's session: give --rig too")
    args.plays = args.plays or ASSEMBLY_MAX_PLAYS
    shape = _shape(args.shape)
    start = None
    if args.start is not None:
        start = read_points_csv(args.start)
        if args.particles is not None and args.particles != start.shape[0]:
            raise InputError(args.start, f"holds {start.shape[0]} start positions but --particles is {args.particles}")
        if start.shape[0] < 2:
            raise InputError(args.start, "holds one start position; an assembly needs at least 2 particles")
    elif args.particles is None:
        raise InputError(None, "give --particles N (or --start CSV with the start positions)")
    n = int(args.particles if args.particles is not None else start.shape[0])
    if n > ASSEMBLY_MAX_PARTICLES:  # before the targets are drawn (minutes for thousands)
        raise InputError(None, f"--particles {n}: at most {ASSEMBLY_MAX_PARTICLES}")
    try:
        points = target_points(shape, n, args.size_mm, 0)  # a shape that cannot take n points fails here, in a second
    except InputError:  # a mask file that does not read: its own message names it
        raise
    except ValueError as exc:
        raise InputError(shape if not isinstance(shape, str) else None, f"--shape {args.shape}: {exc}") from None
    plate = PlateModel.read(args.model)
    check_assembly(plate.plate_size_mm, points, args.plays, size_mm=args.size_mm,  # before a rig is opened
                   particle_diameter_mm=config.particle_diameter_mm if config is not None
                   else DEFAULT_PARTICLE_DIAMETER_MM)
    if config is not None:
        check_same_notes(config.notes, plate.notes, source=args.rig, what="the rig plays",
                         other=f"the plate model {Path(args.model).name} has")
        if not np.allclose(plate.plate_size_mm, config.plate_size_mm):
            raise InputError(args.model, f"is of a {plate.plate_size_mm[0]:g} x {plate.plate_size_mm[1]:g} mm plate, "
                                         f"the rig's is {config.plate_size_mm[0]:g} x {config.plate_size_mm[1]:g} mm")
    if start is not None:
        w, h = plate.plate_size_mm
        outside = ~((start >= 0) & (start <= [w, h])).all(1)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise InputError(args.start, f"start position {i} ({start[i, 0]:g}, {start[i, 1]:g}) mm is off the "
                                         f"{w:g} x {h:g} mm plate")

    from chladni_models.core.progress import progress_bar

    with contextlib.ExitStack() as stack:
        rig = None
        if config is not None:
            import cv2

            from chladni_models.rig import MismatchMonitor, MonitoredRig, open_rig

            cv2.setNumThreads(1)  # the loop's latency on one core
            rig = MonitoredRig(stack.enter_context(open_rig(config, session=session, home_model=plate)),
                               MismatchMonitor(plate), Path(args.model).name, stop=args.stop_on_mismatch)
            if rig.session is not None:  # the session says what it was made of
                rig.session.note(model_sha256=plate.fingerprint())
        what = f"{args.controller} and the other" if args.compare else args.controller
        bar = stack.enter_context(progress_bar(total=args.plays * (2 if args.compare else 1),
                                               desc=f"assemble ({what})", unit="play",
                                               disable=None if show_progress(args) else True, leave=False))
        result = run_assembly(plate, shape, n, controller=args.controller, max_plays=args.plays, seed=args.seed,
                              size_mm=args.size_mm, start_xy=start, noise=args.noise, progress=bar.update,
                              shape_name=args.shape, rig=rig)
        other = None
        if args.compare:  # the same seed: the same start, plate noise and random-note stream
            name = next(c for c in ASSEMBLY_CONTROLLERS if c != args.controller)
            other = run_assembly(plate, shape, n, controller=name, max_plays=args.plays, seed=args.seed,
                                 size_mm=args.size_mm, start_xy=start, noise=args.noise, progress=bar.update,
                                 shape_name=args.shape)
    if rig is not None:
        latencies = np.asarray(rig.latencies_ms)
        result.parameters.update({"rig": str(args.rig), "session": str(session),
                                  "session_plays": rig.session.plays if rig.session is not None else 0,
                                  "latency_ms_p99": float(np.percentile(latencies, 99)) if latencies.size else None,
                                  "model_check": rig.monitor.summary()})
    with atomic_folder(out, force=args.force) as tmp:
        summary = write_assembly_outputs(result, plate, tmp, model_path=str(args.model), command=_command(args),
                                         frames=args.frames, status=logger.info, compare=other)
    summary = summary or assembly_summary(result)
    if args.json:
        print_json({**result.parameters, **summary, "report": str(out / "index.html")})
        return 0
    reached = "never" if summary["plays_to_1mm"] is None else f"after {summary['plays_to_1mm']} plays"
    print(f"{args.controller}: {n} particles into {args.shape} in {summary['plays']} plays: final RMS "
          f"{summary['final_rms_mm']:.2f} mm (start {summary['start_rms_mm']:.2f} mm), "
          f"{summary['within_1mm_fraction']:.0%} within 1 mm, RMS <= 1 mm {reached}, {summary['dropped']} dropped "
          f"({summary['lost']} off the plate), planning {summary['plan_ms_median']:.1f} ms per play (median)")
    if rig is not None:
        print(f"on the rig {args.rig}: loop latency (frame to note) p99 {result.parameters['latency_ms_p99'] or 0:.2f} "
              f"ms; session recorded in {session} ({result.parameters['session_plays']} plays, {disk_size(session)}; "
              f"chladni fit-video "
              f"{session} refits the plate from it)")
    print(out / "index.html")
    return 0
