"""Learning benchmark: success of the learners against episodes, beside the greedy and DP controllers.

Every table is a sweep (docs/sweeps.md): the options below are written as a sweep file, ``chladni sweep`` runs it
on a local Dask cluster (``--workers`` processes, one BLAS and torch thread each, set where the engine starts
them), and the tables are printed from its ``results.parquet``. ``--sweep FILE`` runs a sweep file as it is (the
tables of docs/benchmarks.md are ``benchmarks/sweeps/*.toml``); ``--out DIR`` keeps the sweep folder, and the same
command again skips the cells already finished.

The lab's one-particle task (start (10, 10) mm, target (40, 10) mm, tolerance 1.5 mm, training episodes of 110
plays from starts in the box between start and target): for every plate and seed, train, then roll the greedy
policy out from the start (--rollouts, at most 300 plays) and report success rate and median plays, beside the
greedy and DP controllers (which know the model) on the same plate, and the training time.

    .venv/bin/python benchmarks/learn.py                       # nfq, 20 episodes, reference plates 0-4 + real
    .venv/bin/python benchmarks/learn.py --sweep benchmarks/sweeps/three_particles.toml --out /tmp/three
    .venv/bin/python benchmarks/learn.py --algo nfq-paper --episodes 200 --seeds 0,1,2
    .venv/bin/python benchmarks/learn.py --algo nfq-mlp --set gamma=0.9 --quick   # the MLP alternative
    .venv/bin/python benchmarks/learn.py --quick               # one reference plate, 2 seeds
    .venv/bin/python benchmarks/learn.py --task two --episodes 500 --checkpoints 100 --plates real,ref0 --seeds 0,1,2
    .venv/bin/python benchmarks/learn.py --speed --plates real,ref0   # learning.train beside `chladni train`
    .venv/bin/python benchmarks/learn.py --algo plan --episodes 100 --rollouts 50 \
        --target-success 0.9 --target-ratio 1.2     # the planning learner's acceptance on every plate
    .venv/bin/python benchmarks/learn.py --algo plan --episodes 20 --plates real --rollouts 50 \
        --target-success 1 --target-ratio 1.1

Tasks: "one" (above), "two" ((15,15)->(35,15) and (15,35)->(35,35), tolerance 2 mm) and "three" (a third
particle (15,25)->(35,25)); one note moves every particle. DP is a one-particle controller (nan for several
particles). Plates: reference plates by seed (ref0-ref4) and the real 2020 plate from ../shared/real_plates when
present. Each cell is evaluated as ``chladni evaluate`` does (reset seeds 0, 1, ... from the task's start; the
controllers with their own streams).

--speed times, on each plate of --plates, 200 episodes (or --episodes) of the library call ``learning.train``
(no evaluation rollouts, in this process, one thread as on a sweep's workers) and of the command
``chladni train --eval-every 0`` and ``chladni train`` with its default evaluations (each a new process: wall time
including start-up, imports and writing the run folder, with the threads the command chooses itself), and checks
that they learn the same transitions.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "real_plates"
#: Tasks: (starts, targets, tolerance mm). "one" is the paper's one-particle task, "two" and "three" the
#: several-particle benchmarks of the learning issue (one note moves every particle).
TASKS = {
    "one": ([(10.0, 10.0)], [(40.0, 10.0)], 1.5),
    "two": ([(15.0, 15.0), (15.0, 35.0)], [(35.0, 15.0), (35.0, 35.0)], 2.0),
    "three": ([(15.0, 15.0), (15.0, 25.0), (15.0, 35.0)], [(35.0, 15.0), (35.0, 25.0), (35.0, 35.0)], 2.0),
}


def _toml(value: object) -> str:
    """``value`` as a TOML value (JSON's notation is TOML's for numbers, strings, booleans and arrays)."""
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }" if value else "{}"
    return json.dumps(value)


def sweep_text(args: argparse.Namespace, overrides: dict, plates: list[str]) -> str:
    """The sweep file of the options: one task, one algorithm and setting, one episode budget, the seeds."""
    start, target, tolerance = TASKS[args.task]
    sources = {"real": {"mat": str(SHARED / "maps-2020-5.mat"), "mode_info": str(SHARED / "modeInfo.mat"),
                        "plate_size_mm": 50}}
    baselines = ["greedy", "dp"] if len(start) == 1 else ["greedy"]  # DP moves one particle
    lines = [f"name = {_toml(f'learn {args.algo} {args.task}')}", f"algorithms = {_toml([args.algo])}",
             f"episodes = {_toml([args.episodes])}", f"seeds = {_toml([int(s) for s in args.seeds.split(',')])}",
             "", "[plates]"]
    lines += [f"{p} = {_toml(sources.get(p) or {'reference': int(p.removeprefix('ref'))})}" for p in plates]
    lines += ["", f"[tasks.{args.task}]", f"start = {_toml([list(xy) for xy in start])}",
              f"target = {_toml([list(xy) for xy in target])}", f"tolerance_mm = {tolerance}",
              f"particles = {len(start)}", "", "[settings]", f"default = {_toml(overrides)}", "", "[training]",
              f"eval_every = {args.checkpoints}", "eval_rollouts = 10", "", "[evaluation]",
              f"rollouts = {args.rollouts}", f"baselines = {_toml(baselines)}", ""]
    return "\n".join(lines)


def run_sweep_file(sweep: Path, out: Path, workers: int) -> pd.DataFrame:
    """Run ``chladni sweep SWEEP --out OUT --workers N`` (its progress on this terminal) and read its table."""
    import pandas as pd

    command = [sys.executable, "-m", "pipelines", "sweep", str(sweep), "--out", str(out), "--workers", str(workers)]
    code = subprocess.run(command, cwd=REPO).returncode
    if code not in (0, 1):  # 1: some cells failed, named on stderr; their rows say why
        sys.exit(code)
    return pd.read_parquet(out / "results.parquet")


def print_tables(table: pd.DataFrame, target_success: float | None, target_ratio: float | None) -> None:
    """The tables of docs/benchmarks.md from a sweep's results: one row per plate, task, algorithm, setting and
    episode budget (a column per seed), then the success against episodes of the training checkpoints."""
    failed = table[table["status"] != "ok"]
    for _, row in failed.iterrows():
        print(f"{row['cell']}: failed: {row['error']}")
    ok = table[table["status"] == "ok"]
    keys = ["plate", "task", "algo", "setting", "episodes"]
    seeds = sorted(ok["seed"].unique())
    print("(success rate, median plays) of the final greedy rollouts; median plays / DP over the seeds that "
          "succeed at all")
    print("| plate | task | algo | setting | episodes | " + " | ".join(f"seed {s}" for s in seeds)
          + " | min success | median plays / DP | worst seed / DP | greedy | DP | train s (mean wall) |"
          " cell CPU s (mean) |")
    print("|" + " --- |" * (len(keys) + len(seeds) + 7))
    verdicts = []
    for key, rows in ok.groupby(keys, sort=False):
        by_seed = {int(r["seed"]): r for _, r in rows.iterrows()}
        cells = [f"{by_seed[s]['success_rate']:.0%}, {by_seed[s]['median_plays']:.0f}" if s in by_seed else "-"
                 for s in seeds]
        plays = [r["median_plays"] for r in by_seed.values() if r["success_rate"] > 0]
        dp = float(rows["dp_median_plays"].iloc[0])
        med = float(np.median(plays)) if plays else float("nan")
        worst = float(np.max(plays)) if plays else float("nan")
        low = float(rows["success_rate"].min())
        greedy = f"{rows['greedy_success_rate'].iloc[0]:.0%}, {rows['greedy_median_plays'].iloc[0]:.0f}"
        dp_text = "-" if np.isnan(dp) else f"{rows['dp_success_rate'].iloc[0]:.0%}, {dp:.0f}"
        ratio, worst_ratio = med / dp, worst / dp
        print("| " + " | ".join(str(k) for k in key) + " | " + " | ".join(cells) + f" | {low:.0%} | "
              + ("-" if np.isnan(dp) else f"{ratio:.2f}") + " | " + ("-" if np.isnan(dp) else f"{worst_ratio:.2f}")
              + f" | {greedy} | {dp_text} | {rows['train_s'].mean():.1f} | {rows['cpu_s'].mean():.1f} |")
        name = "/".join(str(k) for k in key)
        if target_success is not None and low < target_success:
            verdicts.append(f"{name}: a seed at {low:.0%} success (target {target_success:.0%})")
        if target_ratio is not None and not ratio <= target_ratio:
            verdicts.append(f"{name}: median plays {ratio:.2f}x DP (target {target_ratio:g}x)")
    if target_success is not None or target_ratio is not None:
        print("\nacceptance: " + ("met on every plate" if not verdicts else "NOT met: " + "; ".join(verdicts)))
    print("\nsuccess against episodes (greedy rollouts of the training checkpoints, mean over seeds):")
    for key, rows in ok.groupby(keys, sort=False):
        curves = [dict(zip(r["curve_episodes"], r["curve_success"], strict=True)) for _, r in rows.iterrows()]
        episodes = sorted({int(e) for c in curves for e in c})
        print("  " + "/".join(str(k) for k in key) + ": "
              + ", ".join(f"{e}: {np.mean([c[e] for c in curves if e in c]):.0%}" for e in episodes))


def _plate_path(name: str, folder: Path) -> Path:
    path = folder / f"{name}.parquet"
    if path.exists():
        return path
    if name == "real":
        from chladni_models.plates.matlab import read_mat_maps

        read_mat_maps(SHARED / "maps-2020-5.mat", plate_size_mm=50.0, mode_info=SHARED / "modeInfo.mat").write(path)
    else:
        from chladni_models.plates.reference import reference_plate

        reference_plate(int(name.removeprefix("ref"))).write(path)
    return path


def _time_cli(plate: Path, algo: str, episodes: int, extra: list[str]) -> tuple[float, int]:
    """Wall time of ``chladni train`` (a new process: start-up, imports, training, writing the run folder) on the
    one-particle task, seed 0, and the transitions it learnt from."""
    import pandas as pd

    START, TARGET, TOL = TASKS["one"]
    out = Path(tempfile.mkdtemp(prefix="chladni-speed-")) / "run"
    command = [sys.executable, "-m", "pipelines", "train", "--model", str(plate),
               "--start", ";".join(f"{x:g},{y:g}" for x, y in START),
               "--target", ";".join(f"{x:g},{y:g}" for x, y in TARGET), "--tolerance-mm", f"{TOL:g}",
               "--episodes", str(episodes), "--algo", algo, "--seed", "0", *extra, "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    return wall, int(pd.read_parquet(out / "learning_log.parquet")["n_transitions"].iloc[-1])


def speed(plate: Path, episodes: int, algos: tuple[str, ...]) -> None:
    """Time ``learning.train`` (no evaluation rollouts) beside ``chladni train`` on ``plate``; for nfq-paper also
    compare one refit with per-note scipy LM on the same data."""
    import gymnasium
    from scipy.optimize import least_squares

    import chladni_models.simulation.env  # noqa: F401
    from chladni_models import learning
    from chladni_models.core.task import TRAIN_MAX_PLAYS, Task
    from chladni_models.sweep import pin_threads

    pin_threads()  # one torch and BLAS thread, as on a sweep's workers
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

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", metavar="FILE", type=Path,
                        help="run this sweep file as it is (the other options of the sweep are ignored)")
    parser.add_argument("--out", metavar="DIR", type=Path,
                        help="the sweep's folder (kept; the same command again skips finished cells; default: a "
                             "new temporary folder)")
    parser.add_argument("--algo", default=DEFAULT_ALGORITHM, choices=list(ALGORITHMS))
    parser.add_argument("--task", default="one", choices=sorted(TASKS), help="one, two or three particles")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--plates", default="ref0,ref1,ref2,ref3,ref4,real")
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--rollouts", type=int, default=100)
    parser.add_argument("--checkpoints", type=int, default=5, help="greedy evaluation every N episodes")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="hyper-parameter override")
    parser.add_argument("--workers", "--jobs", type=int, default=2, help="worker processes of the local cluster")
    parser.add_argument("--quick", action="store_true", help="ref0 only, seeds 0,1, 30 rollouts")
    parser.add_argument("--target-success", type=float, help="acceptance: success rate every seed must reach")
    parser.add_argument("--target-ratio", type=float, help="acceptance: largest median plays / DP of a plate")
    parser.add_argument("--speed", action="store_true", help="only time --episodes (default 200 here) episodes "
                                                                "of learning.train and chladni train on each plate")
    args = parser.parse_args()
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"load average before: {load} on {os.cpu_count()} cores")
    if args.speed:
        folder = Path(tempfile.mkdtemp(prefix="chladni-learn-"))
        for name in args.plates.split(","):
            speed(_plate_path(name, folder), 200 if args.episodes == 20 else args.episodes, (args.algo,))
    else:
        out = args.out or Path(tempfile.mkdtemp(prefix="chladni-learn-")) / "sweep"
        sweep = args.sweep
        if sweep is None:
            if args.quick:
                args.plates, args.seeds, args.rollouts = "ref0", "0,1", 30
            overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
            plates = [p for p in args.plates.split(",") if p != "real" or SHARED.exists()]
            sweep = Path(tempfile.mkdtemp(prefix="chladni-learn-")) / "learn.toml"
            sweep.write_text(sweep_text(args, overrides, plates))
            print(f"sweep file {sweep}:\n{sweep.read_text()}")
        started = time.perf_counter()
        table = run_sweep_file(sweep, out, args.workers)
        print(f"sweep {sweep} -> {out}: {len(table)} cells, {time.perf_counter() - started:.0f} s wall")
        print_tables(table, args.target_success, args.target_ratio)
    print(f"load average after: {', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
