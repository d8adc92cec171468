"""What limits the ``plan`` learner's plays on the reference plates: its planner, or the data it explores (issue 17).

Run with ``.venv/bin/python benchmarks/plan_ceiling.py [--plates ref0,ref1,ref2,ref3,ref4] [--seeds 0,1,2]
[--episodes 100] [--rollouts 50] [--set KEY=JSON ...]``.

On the one-particle task of ``benchmarks/learn.py`` (same environments, seeds and evaluation: the greedy policy's
rollouts from the start with reset seeds 0, 1, ...), for every plate and seed it prints the median plays of the
successful greedy rollouts (and the success rate) of five policies, beside the DP controller on the true model:

- ``learnt``: the ``plan`` learner after ``--episodes`` episodes of its own exploration (the benchmark's cell);
- ``exact``: the same learner's planner (its lattice, its box, its value iteration and one-play lookahead) on the
  true mean move and noise of every note instead of the learnt ones (memory off: nothing is wrong to correct).
  What the planner can do with perfect statistics: the ceiling of the planning itself;
- ``dp data``: a new learner fed, instead of its own exploration, as many episodes of the DP controller's plays
  with a uniformly random note in ``--dp-epsilon`` of them (the same training environment and starts): what the
  learnt statistics give when the data lie along the optimal routes, the ceiling of any exploration for this
  regression;
- ``uniform``: a new learner fed as many plays as the learner made, each from a position drawn uniformly in its
  planning box with a uniformly random note (no trajectories: positions a particle need not be able to reach
  from the task's starts): what data spread evenly over the box give, beside the positions the learner's own
  trajectories visit;
- and where the data are: the share of DP's rollouts that leave the learner's planning box (the box spanned by
  start and target plus ``rbf_margin_mm``), and the median distance from the states of DP's rollouts to the
  nearest state of the learner's own data (mm).

The script reads the plate model (the DP controller, the exact statistics): it is a diagnosis, not a learner.
One BLAS and torch thread.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learn import TASKS, _plate_path


class ExactStatistics:
    """The true per-note statistics of a plate model in the shape of ``MoveStatistics.statistics``: mean move and
    noise per axis (mm; 0 at positions off the plate, where the risk is 1, else 0: the planner's box lies inside
    the plate, and a move beyond it pays the box's wall), and a soft count so large that the greedy plan's
    pessimism (``greedy_prior_plays``) changes nothing."""

    def __init__(self, simulator, n_notes: int) -> None:
        self.simulator, self.n_notes = simulator, n_notes

    def statistics(self, xy_mm: np.ndarray, groups: int = 1) -> tuple[np.ndarray, ...]:
        xy = np.asarray(xy_mm, float).reshape(-1, 2)
        points = np.broadcast_to(xy[None, :, :], (self.n_notes, len(xy), 2))     # one "plate" per note
        notes = np.arange(self.n_notes)
        move = self.simulator.mean_displacement(points, notes).transpose(1, 0, 2)  # (m, A, 2)
        spread = self.simulator.noise_std(points, notes).transpose(1, 0, 2)
        off = np.isnan(move).any(-1)
        return np.nan_to_num(move), np.nan_to_num(spread), off.astype(float), np.full(off.shape, 1e9)


def uniform_learner(task, n_notes: int, config, simulator, n_plays: int, seed: int):
    """A ``plan`` learner fed ``n_plays`` plays, each from a position uniform in its planning box (the lattice's)
    with a uniformly random note, the outcomes drawn by ``simulator``; planned once. Positions, notes and the
    simulator's noise follow from ``seed`` and the simulator's own seed."""
    from chladni_models import learning

    fed = learning.make_learner(task, n_notes, config, seed)
    rng = np.random.default_rng(seed + 3)
    lo, hi = fed.lattice.lo, fed.lattice.hi
    xy = (lo + rng.random((n_plays, 2)) * (hi - lo))[:, None, :]               # (n, 1, 2) mm
    notes = rng.integers(n_notes, size=n_plays)
    after, off = simulator.step(xy, notes)
    fed.stats.add(xy, notes, after, off[:, 0])
    fed.plan()
    return fed


def _greedy(learner, eval_env, task, rollouts: int) -> tuple[float, float]:
    from chladni_models.core import episodes

    ev = episodes.evaluate(eval_env, lambda xy: learner.act(xy, explore=False), task, rollouts, 300, seed=0,
                           on_reset=learner.begin_rollout, batch_policy=learner.act_rollouts)
    s = ev.summary()
    return float(s.success_rate), float(s.median_plays)


def _cell(plate: Path, seed: int, args: argparse.Namespace, overrides: dict) -> dict:
    import chladni_models.simulation.env  # noqa: F401  (registers the environment)
    from chladni_models import learning
    from chladni_models.core.task import TRAIN_MAX_PLAYS, Task
    from chladni_models.plates.model import PlateModel
    from chladni_models.simulation.dp import DPController
    from chladni_models.simulation.rollout import rollout
    from chladni_models.simulation.simulator import Simulator

    start, target, tol = TASKS["one"]
    model = PlateModel.read(plate)
    kw = {"model": model, "start": start, "target": target, "tolerance_mm": tol}
    env = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=TRAIN_MAX_PLAYS, start_mode="box", **kw)
    eval_env = gymnasium.make_vec("chladni/PlateManipulation-v0", num_envs=10,
                                  vectorization_mode="vector_entry_point", max_episode_steps=300, start_mode="fixed",
                                  **kw)
    task = Task.from_env(env, target, tol, start_mm=start)
    config = learning.config_from_dict("plan", overrides)
    row: dict = {"plate": plate.stem, "seed": seed}
    t0 = time.perf_counter()
    learner = learning.train(env, task, config, args.episodes, seed, eval_every=0).learner
    row["learnt"] = _greedy(learner, eval_env, task, args.rollouts)

    dp = DPController(model, target[0], tol)
    sim = Simulator(model, seed=seed + 1)
    dp_runs = rollout(sim, dp, np.tile(np.asarray(start, float)[None], (args.rollouts, 1, 1)), target, tol, 300)
    row["dp"] = (float(dp_runs.success.mean()), float(np.median(dp_runs.plays[dp_runs.success])))
    paths = [dp_runs.positions_mm[:dp_runs.plays[b] + 1, b, 0] for b in range(args.rollouts)]   # (T + 1, 2) each
    states = np.concatenate([path[:-1] for path in paths])               # where DP played from
    lo, hi = learner.lattice.lo, learner.lattice.hi
    row["dp_outside_box"] = float(np.mean([((path < lo) | (path > hi)).any() for path in paths]))
    from scipy.spatial import cKDTree

    own = learner.data.state_mm[:, 0]
    row["dp_to_data_mm"] = float(np.median(cKDTree(own[np.isfinite(own).all(1)]).query(states)[0]))

    uniform = uniform_learner(task, int(env.action_space.n), config, Simulator(model, seed=seed + 5),
                              len(learner.data), seed)
    row["uniform"] = _greedy(uniform, eval_env, task, args.rollouts)

    learner.stats = ExactStatistics(Simulator(model, seed=0), learner.n_notes)
    learner.config = dataclasses.replace(learner.config, memory_radius_mm=0.0)
    learner.plan()
    row["exact"] = _greedy(learner, eval_env, task, args.rollouts)

    fed = learning.make_learner(task, int(env.action_space.n), config, seed)
    rng = np.random.default_rng(seed + 2)
    env_seed = int(np.random.default_rng(seed).integers(2**31))

    def dp_play(xy: np.ndarray) -> int:
        if rng.random() < args.dp_epsilon:
            return int(rng.integers(int(env.action_space.n)))
        return int(dp.act(np.asarray(xy, float)[None], rng)[0])

    for episode in range(1, args.episodes + 1):
        batch, _ = learning.run_episode(env, dp_play, task, TRAIN_MAX_PLAYS, seed=env_seed if episode == 1 else None)
        fed.add_episode(batch)
    row["dp_data"] = _greedy(fed, eval_env, task, args.rollouts)
    row["seconds"] = time.perf_counter() - t0
    return row


def _fmt(pair: tuple[float, float], dp_plays: float) -> str:
    success, plays = pair
    return f"{success:.0%}, {plays:.0f} ({plays / dp_plays:.2f}x)" if np.isfinite(plays) else f"{success:.0%}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plates", default="ref0,ref1,ref2,ref3,ref4")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--rollouts", type=int, default=50)
    parser.add_argument("--dp-epsilon", type=float, default=0.3, help="share of random notes in the DP data")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="plan hyper-parameter")
    parser.add_argument("--plate-folder", default="/tmp/chladni-ceiling-plates", help="plate models are written here")
    args = parser.parse_args()
    from chladni_models.sweep import pin_threads

    pin_threads()
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    folder = Path(args.plate_folder)
    folder.mkdir(parents=True, exist_ok=True)
    print(f"plan {overrides or 'defaults'}, {args.episodes} episodes, {args.rollouts} rollouts, load "
          f"{os.getloadavg()[0]:.1f}")
    print("| plate | seed | learnt | exact statistics | DP data | uniform data | DP | DP leaves the box | DP state to "
          "data, mm |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in args.plates.split(","):
        plate = _plate_path(name, folder)
        for seed in (int(s) for s in args.seeds.split(",")):
            r = _cell(plate, seed, args, overrides)
            dp_plays = r["dp"][1]
            print(f"| {name} | {seed} | {_fmt(r['learnt'], dp_plays)} | {_fmt(r['exact'], dp_plays)} | "
                  f"{_fmt(r['dp_data'], dp_plays)} | {_fmt(r['uniform'], dp_plays)} | {r['dp'][0]:.0%}, "
                  f"{dp_plays:.0f} | {r['dp_outside_box']:.0%} | {r['dp_to_data_mm']:.1f} |", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
