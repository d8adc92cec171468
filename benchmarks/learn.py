"""Learning benchmark: success of the NFQ learners against episodes, beside the greedy and DP controllers.

The lab's one-particle task (start (10, 10) mm, target (40, 10) mm, tolerance 1.5 mm, training episodes of 110
plays from starts in the box between start and target): for every plate and seed, train, then roll the greedy
policy out from the start (--rollouts, at most 300 plays) and report success rate and median plays, beside the
greedy and DP controllers (which know the model) on the same plate, and the training time.

    .venv/bin/python benchmarks/learn.py                       # nfq, 20 episodes, reference plates 0-4 + real
    .venv/bin/python benchmarks/learn.py --algo nfq-paper --episodes 200 --seeds 0,1,2
    .venv/bin/python benchmarks/learn.py --algo nfq-mlp --set gamma=0.9 --quick   # the MLP alternative
    .venv/bin/python benchmarks/learn.py --quick               # one reference plate, 2 seeds
    .venv/bin/python benchmarks/learn.py --task two --episodes 500 --checkpoints 100 --plates real,ref0 --seeds 0,1,2
    .venv/bin/python benchmarks/learn.py --task three --episodes 5000 --checkpoints 500 --plates real,ref0 --seeds 0,1,2
    .venv/bin/python benchmarks/learn.py --speed --plates real,ref0   # learning.train beside `chladni train`
    .venv/bin/python benchmarks/learn.py --algo plan --episodes 100 --rollouts 50 \
        --target-success 0.9 --target-ratio 1.2     # the planning learner's acceptance on every plate
    .venv/bin/python benchmarks/learn.py --algo plan --episodes 20 --plates real --rollouts 50 \
        --target-success 1 --target-ratio 1.1

Tasks: "one" (above), "two" ((15,15)->(35,15) and (15,35)->(35,35), tolerance 2 mm) and "three" (a third
particle (15,25)->(35,25)); one note moves every particle. DP is a one-particle controller (shown as nan for
several particles).

Plates are built on the fly (reference plates by seed; the real 2020 plate from ../shared/real_plates when
present). Runs are spread over --jobs processes (torch single-threaded in each).

--speed times, on each plate of --plates, 200 episodes (or --episodes) of the library call ``learning.train``
(no evaluation rollouts, in this process) and of the command ``chladni train --eval-every 0`` and ``chladni train``
with its default evaluations (each a new process: wall time including start-up, imports and writing the run
folder, with the BLAS threads the command chooses itself), and checks that they learn the same transitions.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

# One BLAS thread per process (set before numpy loads; the workers inherit it): the learner's matrices are
# small, and --jobs processes each running multi-threaded BLAS on the 2 cores slowed training about 6-fold.
# The variables set here are not passed on to the `chladni train` that --speed times: it sets its own.
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_SET_HERE = [v for v in _THREAD_VARS if v not in os.environ]
for _var in _THREAD_VARS:
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "real_plates"
#: Tasks: (starts, targets, tolerance mm). "one" is the paper's one-particle task, "two" and "three" the
#: several-particle benchmarks of the learning issue (one note moves every particle).
TASKS = {
    "one": ([(10.0, 10.0)], [(40.0, 10.0)], 1.5),
    "two": ([(15.0, 15.0), (15.0, 35.0)], [(35.0, 15.0), (35.0, 35.0)], 2.0),
    "three": ([(15.0, 15.0), (15.0, 25.0), (15.0, 35.0)], [(35.0, 15.0), (35.0, 25.0), (35.0, 35.0)], 2.0),
}


def _plate_path(name: str, folder: Path) -> Path:
    path = folder / f"{name}.parquet"
    if path.exists():
        return path
    if name == "real":
        from chladni_models.matlab import read_mat_maps

        read_mat_maps(SHARED / "maps-2020-5.mat", plate_size_mm=50.0, mode_info=SHARED / "modeInfo.mat").write(path)
    else:
        from chladni_models.reference_plate import reference_plate

        reference_plate(int(name.removeprefix("ref"))).write(path)
    return path


def _train_one(job: tuple) -> dict:
    plate, name, algo, seed, episodes, rollouts, overrides, checkpoints, task_name = job
    START, TARGET, TOL = TASKS[task_name]
    import gymnasium
    import torch

    import chladni_models.envs  # noqa: F401
    from chladni_models import learning
    from chladni_models.task import EVAL_MAX_PLAYS, TRAIN_MAX_PLAYS, Task

    torch.set_num_threads(1)
    kw = {"model": str(plate), "start": START, "target": TARGET, "tolerance_mm": TOL}
    env = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=TRAIN_MAX_PLAYS, start_mode="box", **kw)
    ev = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=EVAL_MAX_PLAYS, start_mode="fixed", **kw)
    task = Task.from_env(env, TARGET, TOL, start_mm=START)
    cfg = learning.config_from_dict(algo, overrides)
    t0, c0 = time.perf_counter(), time.process_time()
    res = learning.train(env, task, cfg, episodes, seed, eval_env=ev, eval_every=checkpoints, eval_rollouts=10)
    train_s, train_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    final = learning.evaluate(ev, lambda xy: res.learner.act(xy, explore=False), task, rollouts, EVAL_MAX_PLAYS,
                              seed=10_000 + seed).summary().as_dict()
    return {"plate": name, "algo": algo, "seed": seed, "episodes": episodes, "train_s": train_s,
            "train_cpu_s": train_cpu_s, "transitions": len(res.learner.data), "final": final,
            "curve": {k: v.success_rate for k, v in res.checkpoints.items()}}


def _controllers(plate: Path, rollouts: int, task_name: str = "one") -> dict:
    from chladni_models.controllers import make_controller, rollout
    from chladni_models.simulator import Simulator
    from chladni_models.task import EVAL_MAX_PLAYS

    START, TARGET, TOL = TASKS[task_name]
    out = {}
    start = np.broadcast_to(np.array(START), (rollouts, len(START), 2)).copy()
    for k, name in enumerate(("greedy", "dp")):
        if name == "dp" and len(START) > 1:
            out[name] = {"success_rate": float("nan"), "median_plays": float("nan")}   # DP: one particle only
            continue
        ctrl = make_controller(name, plate, TARGET, tolerance_mm=TOL)
        res = rollout(Simulator(plate, seed=k), ctrl, start, TARGET, TOL, EVAL_MAX_PLAYS,
                      rng=np.random.default_rng(k))
        ok = res.plays[res.success]
        out[name] = {"success_rate": float(res.success.mean()),
                     "median_plays": float(np.median(ok)) if ok.size else float("nan")}
    return out


def _time_cli(plate: Path, algo: str, episodes: int, extra: list[str]) -> tuple[float, int]:
    """Wall time of ``chladni train`` (a new process: start-up, imports, training, writing the run folder) on the
    one-particle task, seed 0, and the transitions it learnt from."""
    import pandas as pd

    START, TARGET, TOL = TASKS["one"]
    out = Path(tempfile.mkdtemp(prefix="chladni-speed-")) / "run"
    env = {k: v for k, v in os.environ.items() if k not in _SET_HERE}
    command = [sys.executable, "-m", "pipelines", "train", "--model", str(plate),
               "--start", ";".join(f"{x:g},{y:g}" for x, y in START),
               "--target", ";".join(f"{x:g},{y:g}" for x, y in TARGET), "--tolerance-mm", f"{TOL:g}",
               "--episodes", str(episodes), "--algo", algo, "--seed", "0", *extra, "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    return wall, int(pd.read_parquet(out / "learning_log.parquet")["n_transitions"].iloc[-1])


def speed(plate: Path, episodes: int, algos: tuple[str, ...]) -> None:
    """Time ``learning.train`` (no evaluation rollouts) beside ``chladni train`` on ``plate``; for nfq-paper also
    compare one refit with per-note scipy LM on the same data."""
    import gymnasium
    import torch
    from scipy.optimize import least_squares

    import chladni_models.envs  # noqa: F401
    from chladni_models import learning
    from chladni_models.task import TRAIN_MAX_PLAYS, Task

    torch.set_num_threads(1)
    START, TARGET, TOL = TASKS["one"]
    kw = {"model": str(plate), "start": START, "target": TARGET, "tolerance_mm": TOL}
    env = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=TRAIN_MAX_PLAYS, start_mode="box", **kw)
    task = Task.from_env(env, TARGET, TOL, start_mm=START)
    for algo in algos:
        t0 = time.perf_counter()
        res = learning.train(env, task, learning.config_from_dict(algo), episodes, 0)
        print(f"{plate.stem}, {algo}: learning.train {episodes} episodes ({len(res.learner.data)} transitions) in "
              f"{time.perf_counter() - t0:.1f} s, no evaluation rollouts")
        for label, extra in (("chladni train --eval-every 0", ["--eval-every", "0"]),
                             ("chladni train (default evaluations)", [])):
            wall, transitions = _time_cli(plate, algo, episodes, extra)
            same = "same transitions" if transitions == len(res.learner.data) else f"{transitions} transitions (!)"
            print(f"{plate.stem}, {algo}: {label} {episodes} episodes in {wall:.1f} s wall (start-up, run folder "
                  f"included; {same})")
        if algo != "nfq-paper":
            continue
        learner = res.learner
        t0 = time.perf_counter()
        learner.fit()
        ours = time.perf_counter() - t0
        d = learner.data
        targets = learning.q_targets_paper(d.reward, learner.q_values(d.next_state_mm), d.terminal,
                                           learner.config.gamma)
        x_all = learning.scale_inputs(d.state_mm, task)
        n_par = learner.nets.n_params
        _, h, dim = learner.nets.shape
        start_params = learner.nets.params.numpy()

        def resid(p: np.ndarray, x: np.ndarray, y: np.ndarray, h: int = h, dim: int = dim) -> np.ndarray:
            w1, b1 = p[: h * dim].reshape(h, dim), p[h * dim: h * dim + h]
            w2, b2 = p[h * dim + h: h * dim + 2 * h], p[-1]
            return (1.0 / (1.0 + np.exp(-(x @ w1.T + b1)))) @ w2 + b2 - y

        t0 = time.perf_counter()
        for a in range(learner.n_notes):
            rows = np.flatnonzero(d.action == a)
            if rows.size >= n_par:  # scipy's 'lm' needs at least as many residuals as parameters
                least_squares(resid, start_params[a], method="lm", args=(x_all[rows], targets[rows]),
                              max_nfev=100 * n_par)
        ref = time.perf_counter() - t0
        print(f"  one refit of all 52 notes on {len(d)} transitions: batched torch LM {ours:.2f} s, "
              f"scipy least_squares(method='lm') note by note {ref:.2f} s")


def main() -> int:
    from chladni_models.learning import ALGORITHMS, DEFAULT_ALGORITHM
    from chladni_models.task import EVAL_MAX_PLAYS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default=DEFAULT_ALGORITHM, choices=list(ALGORITHMS))
    parser.add_argument("--task", default="one", choices=sorted(TASKS), help="one, two or three particles")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--plates", default="ref0,ref1,ref2,ref3,ref4,real")
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--rollouts", type=int, default=100)
    parser.add_argument("--checkpoints", type=int, default=5, help="greedy evaluation every N episodes")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="hyper-parameter override")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="ref0 only, seeds 0,1, 30 rollouts")
    parser.add_argument("--json", metavar="FILE", help="also write every result as JSON")
    parser.add_argument("--target-success", type=float, help="acceptance: success rate every seed must reach")
    parser.add_argument("--target-ratio", type=float, help="acceptance: largest median plays / DP of a plate")
    parser.add_argument("--speed", action="store_true", help="only time --episodes (default 200 here) episodes "
                                                                "of learning.train and chladni train on each plate")
    args = parser.parse_args()
    if args.speed:
        folder = Path(tempfile.mkdtemp(prefix="chladni-learn-"))
        print(f"load average before: {', '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
        for name in args.plates.split(","):
            speed(_plate_path(name, folder), 200 if args.episodes == 20 else args.episodes, (args.algo,))
        print(f"load average after: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
        return 0
    if args.quick:
        args.plates, args.seeds, args.rollouts = "ref0", "0,1", 30
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    plates = [p for p in args.plates.split(",") if p != "real" or SHARED.exists()]
    seeds = [int(s) for s in args.seeds.split(",")]
    folder = Path(tempfile.mkdtemp(prefix="chladni-learn-"))
    paths = {name: _plate_path(name, folder) for name in plates}
    jobs = [(paths[p], p, args.algo, s, args.episodes, args.rollouts, overrides, args.checkpoints, args.task)
            for p in plates for s in seeds]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_train_one, jobs))
        refs = dict(zip(plates, pool.map(_controllers, [paths[p] for p in plates], [args.rollouts] * len(plates),
                                         [args.task] * len(plates)), strict=True))
    print(f"load average at the end: {', '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores "
          f"(a shared machine: the wall times are pessimistic, the CPU times less so)")
    print(f"{args.algo}, task {args.task} {TASKS[args.task]}, {args.episodes} episodes, overrides "
          f"{overrides or 'none'}; greedy evaluation over {args.rollouts} rollouts of at most {EVAL_MAX_PLAYS} plays "
          f"(success rate, median plays)")
    print("| plate | " + " | ".join(f"seed {s}" for s in seeds)
          + " | min success | median plays / DP | worst seed / DP | greedy | DP | train s (mean wall, CPU) |")
    print("|" + " --- |" * (len(seeds) + 7))
    verdicts = []
    for p in plates:
        rows = [r for r in results if r["plate"] == p]
        cells = [f"{r['final']['success_rate']:.0%}, {r['final']['median_plays']:.0f}" for r in rows]
        steps = [r["final"]["median_plays"] for r in rows if r["final"]["success_rate"] > 0]
        med = float(np.median(steps)) if steps else float("nan")
        worst = float(np.max(steps)) if steps else float("nan")
        dp, gr = refs[p]["dp"], refs[p]["greedy"]
        low = min(r["final"]["success_rate"] for r in rows)
        print(f"| {p} | " + " | ".join(cells) + f" | {low:.0%} | "
              f"{med / dp['median_plays']:.2f} | {worst / dp['median_plays']:.2f} | "
              f"{gr['success_rate']:.0%}, {gr['median_plays']:.0f} | "
              f"{dp['success_rate']:.0%}, {dp['median_plays']:.0f} | "
              f"{np.mean([r['train_s'] for r in rows]):.1f}, {np.mean([r['train_cpu_s'] for r in rows]):.1f} |")
        if args.target_success is not None and low < args.target_success:
            verdicts.append(f"{p}: a seed at {low:.0%} success (target {args.target_success:.0%})")
        if args.target_ratio is not None and not med / dp["median_plays"] <= args.target_ratio:
            verdicts.append(f"{p}: median plays {med / dp['median_plays']:.2f}x DP (target {args.target_ratio:g}x)")
    if args.target_success is not None or args.target_ratio is not None:
        print("\nacceptance: " + ("met on every plate" if not verdicts else "NOT met: " + "; ".join(verdicts)))
    print("\nsuccess against episodes (10 greedy rollouts per checkpoint, mean over seeds):")
    for p in plates:
        rows = [r for r in results if r["plate"] == p]
        eps = sorted({int(k) for r in rows for k in r["curve"]})
        print(f"  {p}: " + ", ".join(f"{e}: {np.mean([r['curve'][e] for r in rows]):.0%}" for e in eps))
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "controllers": refs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
