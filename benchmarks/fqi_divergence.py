"""Why the paper's fitted Q iteration with gamma > 0 diverges on these plates, measured (issue 17).

Run with ``.venv/bin/python benchmarks/fqi_divergence.py [--plates ref0,real] [--episodes 60] [--seed 0]``.

For ``--algo nfq-paper`` (the paper's Algorithm 1: one 2-7-1 network per note, targets ``R + gamma max_b
Q_{k-1}(s', b)``, refitted by Levenberg-Marquardt after every episode) at gamma 0.9 and at gamma 0, on the
one-particle task, it prints after every ``--every`` episodes:

- ``max Q``: the mean over the stored transitions of ``max_b Q(s', b)``, mm (what the targets bootstrap from);
- ``bound``: ``r_max / (1 - gamma)``, the largest value any policy's discounted return can have, with ``r_max``
  the largest reward observed so far (a Q above it is an overestimate, whatever the policy);
- ``above``: the share of the transitions whose ``max_b Q(s', b)`` exceeds the bound;
- ``Q of the best-known note``: the same mean (over at most 2,000 transitions) of ``Q(s', a)`` for the note the
  data have most of at ``s'`` (the note played most often from within 2 mm), against the max: the gap is the part
  of the max that comes from notes with few transitions, where a network extrapolates;
- the greedy policy's success in 10 rollouts from the start.

Same seeds, same environment as ``benchmarks/learn.py``; one BLAS and torch thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learn import SHARED, TASKS, _plate_path


def _run(plate: Path, gamma: float, episodes: int, every: int, seed: int) -> None:
    import chladni_models.simulation.env  # noqa: F401  (registers the environment)
    from chladni_models import learning
    from chladni_models.core.task import TRAIN_MAX_PLAYS, Task
    from chladni_models.sweep import pin_threads

    pin_threads()
    start, target, tol = TASKS["one"]
    kw = {"model": str(plate), "start": start, "target": target, "tolerance_mm": tol}
    env = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=TRAIN_MAX_PLAYS, start_mode="box", **kw)
    eval_env = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=300, start_mode="fixed", **kw)
    task = Task.from_env(env, target, tol, start_mm=start)
    config = learning.config_from_dict("nfq-paper", {"gamma": gamma})
    learner = learning.make_learner(task, int(env.action_space.n), config, seed)
    env_seed = int(np.random.default_rng(seed).integers(2**31))
    t0 = time.perf_counter()
    print(f"{plate.stem}, gamma {gamma}:")
    for episode in range(1, episodes + 1):
        batch, _ = learning.run_episode(env, lambda xy: learner.act(xy, explore=True), task, TRAIN_MAX_PLAYS,
                                        seed=env_seed if episode == 1 else None)
        learner.add_episode(batch)
        if episode % every and episode != episodes:
            continue
        d = learner.data
        q_next = learner.q_values(d.next_state_mm)                        # (n, A)
        r_max = float(max(d.reward.max(), 1e-9))
        bound = r_max / (1.0 - gamma) if gamma < 1 else np.inf
        best = q_next.max(axis=1)
        # The note most played from near each s' (within 2 mm): the part of the data the networks know best. On
        # at most 2,000 transitions (evenly spaced), so that the (m, n) neighbour table stays small.
        xy = d.state_mm[:, 0]
        rows = np.unique(np.linspace(0, len(d) - 1, min(len(d), 2000)).astype(int))
        nxt = d.next_state_mm[rows, 0]
        near = ((nxt[:, None, :] - xy[None, :, :]) ** 2).sum(-1) <= 4.0  # (m, n)
        onehot = np.eye(q_next.shape[1], dtype=np.int64)[d.action]          # (n, A)
        counts = near.astype(np.int64) @ onehot                            # (m, A) plays of each note near s'
        known = q_next[rows, counts.argmax(1)]
        ev = episodes.evaluate(eval_env, lambda xy: learner.act(xy, explore=False), task, 10, 300, seed=seed * 1000 + 7)
        print(f"  episode {episode:4d}: transitions {len(d):6d}  max Q {best.mean():8.3f} mm  bound {bound:6.2f} mm  "
              f"above {np.mean(best > bound):6.1%}  Q of the best-known note {known.mean():8.3f} mm  "
              f"greedy success {ev.success.mean():4.0%}  ({time.perf_counter() - t0:.0f} s)", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plates", default="ref0,real")
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--every", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gammas", default="0.9,0")
    parser.add_argument("--plate-folder", default="/tmp/chladni-fqi-plates", help="plate models are written here")
    args = parser.parse_args()
    folder = Path(args.plate_folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name in args.plates.split(","):
        if name == "real" and not (SHARED / "maps-2020-5.mat").exists():
            print(f"{name}: skipped ({SHARED} is absent)")
            continue
        plate = _plate_path(name, folder)
        for gamma in (float(g) for g in args.gammas.split(",")):
            _run(plate, gamma, args.episodes, args.every, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
