"""Closed-loop control on a rig: a trained policy or a reference controller plays notes until the particles arrive.

`chladni control --rig RIG.json --policy RUN_DIR --target X,Y` (or `--controller greedy|dp --model PLATE`) runs
--episodes closed-loop episodes on the rig of rig.json (docs/rig.md): each episode brings the particles to --start
(a virtual rig places them; a real rig homes them with greedy on --model, or asks the operator), then plays the
note the policy or controller chooses from the tracked positions until every particle is within --tolerance-mm of
its target, a particle is lost, or --max-plays. A live progress line shows the episode, the play and the
distance to the target; the summary gives the success rate, the plays to the target, and the loop's latency from
the frame grabbed to the note chosen. The session is recorded into --session (a recording folder that
`chladni fit-video` refits the plate model from).
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable
from typing import Any, NamedTuple

from ._common import check_minimums, disk_size, positions, positive_float, random_seed, show_progress

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.core.task import TOLERANCE_MM
    from chladni_models.simulation.dp import DP_GRID

    parser.add_argument("--rig", required=True, metavar="RIG.json", help="the rig's configuration (docs/rig.md)")
    chooser = parser.add_mutually_exclusive_group(required=True)
    chooser.add_argument("--policy", metavar="RUN_DIR", help="a trained policy (the run folder of chladni train)")
    chooser.add_argument("--controller", choices=("greedy", "dp"), help="a reference controller on --model")
    parser.add_argument("--model", metavar="PLATE.parquet",
                        help="the plate model the controller plans on (required with --controller); a real rig also "
                             "homes its particles with greedy on it")
    parser.add_argument("--target", type=positions, required=True, metavar="X,Y[;X,Y...]",
                        help="target of each particle, mm")
    parser.add_argument("--start", type=positions, default=None, metavar="X,Y[;X,Y...]",
                        help="start of each particle, mm (default: the policy's start; required with --controller)")
    parser.add_argument("--tolerance-mm", type=positive_float, default=None,
                        help=f"arrival radius, mm (default: the policy's, else {TOLERANCE_MM:g})")
    parser.add_argument("--episodes", type=int, default=1, help="closed-loop episodes (default: 1)")
    parser.add_argument("--max-plays", type=int, default=None,
                        help="plays per episode at most (default and upper bound: the rig's "
                             "safety.max_plays_per_episode)")
    dp_grid = DP_GRID
    parser.add_argument("--dp-grid", type=int, default=dp_grid, help=f"dp lattice nodes per axis (default: {dp_grid})")
    parser.add_argument("--session", default=None, metavar="SESSION_DIR",
                        help="record the session into this new folder (default: rig-sessions/control-<UTC time>)")
    parser.add_argument("--stop-on-mismatch", action="store_true",
                        help="stop the session when the plate does not behave like --model (a controller's plan, "
                             "or the homing model; docs/rig.md, \"Is the plate the model?\"); without it, one "
                             "warning line and model_check in the summary")
    parser.add_argument("--seed", type=random_seed, default=0, help="seed of the episodes (default: 0)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


class _Chooser(NamedTuple):
    """What chooses the notes: ``choose(xy (P, 2)) -> note``, the plate model it plans on (or None), its task's
    defaults (``start``, ``tolerance``), what to call at the start of each episode (a policy that remembers its
    episode; or None) and the policy's sha256 (or None)."""

    choose: Callable[[Any], int]
    model: Any
    start: list | None
    tolerance: float
    begin_episode: Callable[[], None] | None
    policy_sha256: str | None


def _chooser(args: argparse.Namespace, notes) -> _Chooser:
    """The :class:`_Chooser` of ``--policy`` or ``--controller``, checked against the rig's ``notes``."""
    from pathlib import Path

    import numpy as np

    from chladni_models.core.errors import InputError
    from chladni_models.core.notes import check_same_notes
    from chladni_models.plates.model import PlateModel

    model = PlateModel.read(args.model) if args.model else None
    if model is not None:
        check_same_notes(notes, model.notes, source=args.rig, what="the rig plays",
                         other=f"the plate model {Path(args.model).name} has")
    if args.policy:
        import torch

        from chladni_models.runs.folder import RunFolder

        torch.set_num_threads(1)
        folder = RunFolder(args.policy)
        learner = folder.learner
        if learner.n_notes != len(notes):
            raise InputError(args.policy, f"the policy plays {learner.n_notes} notes but the rig has {len(notes)}")
        if folder.doc.get("notes") is not None:  # runs trained before 2026-12-25 record only the count
            check_same_notes(notes, folder.doc["notes"], source=args.rig, what="the rig plays",
                             other=f"the policy in {args.policy} was trained on")
        task = learner.task
        target = np.asarray(args.target, float)
        if target.shape != np.shape(task.target_mm) or not np.allclose(target, task.target_mm):
            raise InputError(None, f"--target: the policy in {args.policy} was trained for target "
                                   f"{np.asarray(task.target_mm).tolist()} mm, not {target.tolist()}")

        def choose(xy):
            return learner.act(xy, explore=False)

        start = None if task.start_mm is None else np.asarray(task.start_mm).tolist()
        return _Chooser(choose, model, start, float(task.tolerance_mm), getattr(learner, "begin_rollout", None),
                        folder.weights_sha256)
    from chladni_models.simulation.controllers import make_controller

    if model is None:
        raise InputError(None, f"--controller {args.controller} needs --model PLATE.parquet (the model it plans on)")
    if args.start is None:
        raise InputError(None, f"--controller {args.controller} needs --start X,Y[;X,Y...]")
    if args.controller == "dp" and len(args.target) != 1:
        raise InputError(None, "the dp controller moves one particle: give one --start and one --target")
    from chladni_models.core.task import TOLERANCE_MM

    tolerance = args.tolerance_mm or TOLERANCE_MM
    options = {"grid": args.dp_grid, "progress": True} if args.controller == "dp" else {}
    controller = make_controller(args.controller, model, np.asarray(args.target, float), tolerance_mm=tolerance,
                                 **options)
    rng = np.random.default_rng(args.seed)

    def choose(xy):
        return int(controller.act(np.asarray(xy, float)[None], rng)[0])

    return _Chooser(choose, model, None, tolerance, None, None)


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    import cv2
    import numpy as np

    from chladni_models.core.episodes import evaluate
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import sha256_file
    from chladni_models.core.progress import progress_bar
    from chladni_models.core.task import Task, distance_to_target
    from chladni_models.rig import MismatchMonitor, MonitoredRig, open_rig, read_rig_config
    from chladni_models.simulation.env import PlateEnv

    from ._common import print_json, rig_play_limit, rig_session

    check_minimums(("--episodes", args.episodes, 1), ("--max-plays", args.max_plays, 1))
    if args.dp_grid < 3:
        raise InputError(None, f"--dp-grid must be at least 3, got {args.dp_grid}")
    session = rig_session(args.session, "control")
    config = read_rig_config(args.rig)
    max_plays = rig_play_limit(config, "--max-plays", args.max_plays)
    choose, model, policy_start, tolerance, begin_episode, policy_sha256 = _chooser(args, config.notes)
    # What the session is made of, said in its recording.json and in the summary.
    made_of = {"model_sha256": model.fingerprint() if model is not None else None, "policy_sha256": policy_sha256}
    if args.tolerance_mm is not None:
        tolerance = args.tolerance_mm
    start = args.start if args.start is not None else policy_start
    if start is None:
        raise InputError(None, "--start is needed: the policy records no start")
    target = np.asarray(args.target, float)
    start = np.asarray(start, float)
    task = Task(target, tolerance, config.plate_size_mm, start)
    try:
        task.check()
    except ValueError as exc:
        raise InputError(None, f"--start/--target: {exc}") from None
    cv2.setNumThreads(1)  # the loop's latency on one core
    t0 = time.perf_counter()
    with open_rig(config, session=session, home_model=model) as rig:
        if rig.session is not None:  # the session says what it was made of
            rig.session.note(**made_of)
        # Every play on a model's plate is checked against the model (one warning line, or a stop).
        plate = rig if model is None else MonitoredRig(rig, MismatchMonitor(model), Path(args.model).name,
                                                        stop=args.stop_on_mismatch)
        env = PlateEnv(rig=plate, start=start.tolist(), target=target.tolist(), tolerance_mm=tolerance,
                       start_mode="fixed")
        with progress_bar(total=args.episodes, desc="control", unit="episode", leave=False,
                          disable=None if show_progress(args) else True) as bar:
            episode_now = [0]

            def show(plays_made: int, xy: np.ndarray) -> None:
                bar.set_postfix_str(f"episode {episode_now[0] + 1}/{args.episodes}, play {plays_made}, distance "
                                    f"{float(distance_to_target(xy, target).max()):.2f} mm", refresh=True)

            def done(i: int, episode) -> None:
                episode_now[0] = i + 1
                bar.update(1)
                logger.info("episode %d: %s after %d plays", i, "arrived" if episode.success else
                            "lost a particle" if episode.lost else "play limit", episode.plays)

            result = evaluate(env, choose, task, args.episodes, max_plays, args.seed, on_reset=begin_episode,
                              on_play=show, on_episode=done)
        latencies = np.asarray(rig.latencies_ms)
    recorded = rig.session.plays if rig.session is not None else 0  # after close: the last play is written then
    elapsed = time.perf_counter() - t0
    summary = result.summary().as_dict()
    summary.update({"rig": str(args.rig), "chooser": f"policy {args.policy}" if args.policy else
                    f"{args.controller} on {args.model}", "start_mm": start.tolist(), "target_mm": target.tolist(),
                    "tolerance_mm": tolerance, "plays_per_episode": result.plays.tolist(),
                    "success_per_episode": result.success.tolist(),
                    "latency_ms_median": float(np.median(latencies)) if latencies.size else None,
                    "latency_ms_p99": float(np.percentile(latencies, 99)) if latencies.size else None,
                    "latency_ms_max": float(latencies.max()) if latencies.size else None,
                    "session": str(session), "session_plays": recorded, "elapsed_s": round(elapsed, 2),
                    "rig_sha256": sha256_file(args.rig), **made_of,
                    "model_check": plate.monitor.summary() if model is not None else None})
    if args.json:
        print_json(summary)
        return 0

    def fmt(v: float) -> str:
        return "-" if v is None or not np.isfinite(v) else f"{v:g}"

    print(f"{summary['chooser']} on {args.rig}: {args.episodes} episode(s), success {summary['success_rate']:.0%}, "
          f"lost {summary['lost_rate']:.0%}, play limit {summary['timeout_rate']:.0%}")
    print(f"plays to target: median {fmt(summary['median_plays'])} (quartiles {fmt(summary['plays_q25'])}-"
          f"{fmt(summary['plays_q75'])}); loop latency (frame to note) median {summary['latency_ms_median'] or 0:.2f} "
          f"ms, p99 {summary['latency_ms_p99'] or 0:.2f} ms")
    print(f"session recorded in {session} ({recorded} plays, {disk_size(session)}; chladni fit-video {session} refits "
          f"the plate from it); {elapsed:.1f} s")
    return 0
