"""Standard RL agents beside the project's learners, on the same environment and the same budget of plays.

The lab's one-particle task (start (10, 10) mm, target (40, 10) mm, tolerance 1.5 mm; training episodes of 110
plays from starts drawn in the box between start and target, ``chladni/PlateManipulation-v0``), the same plates,
seeds and budgets for every agent; then --rollouts greedy (deterministic) rollouts from the start, at most 300
plays each (success rate, median plays of the successful ones), with reset seeds ``10000 + seed, ...`` (those
of benchmarks/learn.py).

Agents:

* ``dqn``, ``ppo``: Stable-Baselines3 DQN and PPO with their default hyper-parameters (``MlpPolicy``), trained
  for the budget of plays (``total_timesteps``), seeded with the seed; PPO's rollout is ``n_steps`` = half the
  budget (at most 2,200 plays: 20 episodes) and its mini-batch one episode (110), since its default 2,048-play
  rollouts would overrun a budget of 2,200 to 4,096 plays (PPO always completes a rollout);
* ``tabular``: Q-learning on a grid of the plate (:class:`TabularConfig`: 1 mm cells, gamma 0.9, step size 0.3,
  epsilon from 1 to 0.1 over the first half of the budget), the textbook baseline;
* ``plan``, ``nfq``, ``nfq-paper``, ...: the project's learners (``chladni_models.learning``) for budget / 110
  episodes (at most the budget: an episode that arrives or loses its particle ends before 110 plays).

The plays each run actually made are in the JSON (``plays``).

    .venv/bin/python benchmarks/peers.py                      # every agent, 2,200 and 22,000 plays, 6 plates x 5 seeds
    .venv/bin/python benchmarks/peers.py --quick              # ref0, seeds 0-1, 2,200 plays
    .venv/bin/python benchmarks/peers.py --agents tabular,plan --budgets 2200 --plates real --seeds 0

Runs are spread over --jobs processes (torch single-threaded in each).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learn import TASKS, _plate_path  # noqa: E402

#: The standard agents of this benchmark (the project's learners are named by their registry names).
PEERS = ("dqn", "ppo", "tabular")
#: Plays per training episode (the paper's 110): the project's learners train budget / this many episodes.
EPISODE_PLAYS = 110


@dataclass(frozen=True)
class TabularConfig:
    """Q-learning on a grid of the plate (the textbook baseline)."""

    #: Side of a grid cell, mm (the state is the cell of the particle).
    cell_mm: float = 1.0
    #: Discount factor (the paper's 0.9).
    gamma: float = 0.9
    #: Step size of the Q update.
    alpha: float = 0.3
    #: Probability of a random note at the first play.
    epsilon_start: float = 1.0
    #: Probability of a random note after ``epsilon_decay_fraction`` of the budget (linear in between).
    epsilon_end: float = 0.1
    #: Fraction of the budget over which epsilon decays.
    epsilon_decay_fraction: float = 0.5


class TabularQ:
    """Tabular Q-learning on cells of the plate; all positions of a cell share one row of Q.

    Parameters
    ----------
    plate_size_mm : (float, float)
    n_particles, n_notes : int
    config : TabularConfig
    seed : int
        Seeds the exploration.
    """

    def __init__(self, plate_size_mm: tuple[float, float], n_particles: int, n_notes: int, config: TabularConfig,
                 seed: int) -> None:
        self.config = config
        self.cells = [int(np.ceil(s / config.cell_mm)) for s in plate_size_mm]
        self.n_particles, self.n_notes = n_particles, n_notes
        self.q = np.zeros((int(np.prod(self.cells)) ** n_particles, n_notes))
        self.rng = np.random.default_rng(seed)

    def state(self, xy_mm: np.ndarray) -> int:
        """Cell index of positions (P, 2) mm."""
        ij = np.clip((np.asarray(xy_mm, float).reshape(-1, 2) // self.config.cell_mm).astype(int), 0,
                     np.array(self.cells) - 1)
        flat = ij[:, 1] * self.cells[0] + ij[:, 0]
        index = 0
        for f in flat:
            index = index * self.cells[0] * self.cells[1] + int(f)
        return index

    def act(self, xy_mm: np.ndarray, epsilon: float = 0.0) -> int:
        """Epsilon-greedy note (ties broken at random)."""
        if epsilon > 0 and self.rng.random() < epsilon:
            return int(self.rng.integers(self.n_notes))
        row = self.q[self.state(xy_mm)]
        return int(self.rng.choice(np.flatnonzero(row == row.max())))

    def learn(self, env: Any, budget_plays: int, seed: int) -> None:
        """Q-learning for ``budget_plays`` plays of ``env`` (episodes end as the environment says)."""
        c = self.config
        obs, _ = env.reset(seed=seed)
        for t in range(budget_plays):
            frac = min(t / max(c.epsilon_decay_fraction * budget_plays, 1), 1.0)
            eps = c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)
            s = self.state(obs)
            a = self.act(obs, eps)
            obs, reward, terminated, truncated, _ = env.step(a)
            target = reward if terminated else reward + c.gamma * self.q[self.state(obs)].max()
            self.q[s, a] += c.alpha * (target - self.q[s, a])
            if terminated or truncated:
                obs, _ = env.reset()


class CountPlays(gymnasium.Wrapper):
    """Counts the plays (``step`` calls) made through an environment: the budget actually spent."""

    def __init__(self, env: Any) -> None:
        super().__init__(env)
        self.plays = 0

    def step(self, action: Any) -> Any:
        """One play of the wrapped environment, counted."""
        self.plays += 1
        return self.env.step(action)


def ppo_rollout_plays(budget_plays: int) -> int:
    """PPO's ``n_steps``: half the budget in whole episodes, at least one episode, at most 20."""
    return int(min(max(budget_plays // 2 // EPISODE_PLAYS, 1), 20) * EPISODE_PLAYS)


def _run(job: tuple) -> dict:
    """Train one agent on one plate with one seed and budget; evaluate its greedy policy."""
    plate, name, agent, seed, budget, rollouts, task_name = job
    import torch

    import chladni_models.simulation.env  # noqa: F401
    from chladni_models import learning
    from chladni_models.core import episodes
    from chladni_models.core.task import EVAL_MAX_PLAYS, Task

    torch.set_num_threads(1)
    start, target, tol = TASKS[task_name]
    kw = {"model": str(plate), "start": start, "target": target, "tolerance_mm": tol}
    env = CountPlays(gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=EPISODE_PLAYS,
                                    start_mode="box", **kw))
    ev = gymnasium.make("chladni/PlateManipulation-v0", max_episode_steps=EVAL_MAX_PLAYS, start_mode="fixed", **kw)
    on_reset = None  # the project's learners: a policy that remembers its episode starts each rollout afresh
    task = Task.from_env(env, target, tol, start_mm=start)
    shape = env.observation_space.shape
    extra: dict[str, Any] = {}
    t0 = time.perf_counter()
    if agent in ("dqn", "ppo"):
        from stable_baselines3 import DQN, PPO

        options = {"n_steps": ppo_rollout_plays(budget), "batch_size": EPISODE_PLAYS} if agent == "ppo" else {}
        model = (DQN if agent == "dqn" else PPO)("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **options)
        model.learn(total_timesteps=budget)

        def policy(xy: np.ndarray) -> int:
            return int(model.predict(np.asarray(xy, np.float32).reshape(shape), deterministic=True)[0])
    elif agent == "tabular":
        q = TabularQ(task.plate_size_mm, task.n_particles, int(env.action_space.n), TabularConfig(), seed)
        q.learn(env, budget, seed)

        def policy(xy: np.ndarray) -> int:
            return q.act(xy)
    else:
        result = learning.train(env, task, learning.config_from_dict(agent), budget // EPISODE_PLAYS, seed)
        extra["transitions"] = len(result.learner.data)

        def policy(xy: np.ndarray) -> int:
            return result.learner.act(xy, explore=False)
        on_reset = getattr(result.learner, "begin_rollout", None)
    train_s = time.perf_counter() - t0
    final = episodes.evaluate(ev, policy, task, rollouts, EVAL_MAX_PLAYS, seed=10_000 + seed,
                              on_reset=on_reset).summary().as_dict()
    return {"plate": name, "agent": agent, "seed": seed, "budget": budget, "plays": env.plays,
            "train_s": train_s, "final": final, **extra}


def _dp_plays(plate: Path, rollouts: int) -> float:
    """Median plays of the DP controller (which knows the model) from the start."""
    from chladni_models.core.task import EVAL_MAX_PLAYS
    from chladni_models.simulation.controllers import make_controller
    from chladni_models.simulation.rollout import rollout
    from chladni_models.simulation.simulator import Simulator

    start, target, tol = TASKS["one"]
    res = rollout(Simulator(plate, seed=1), make_controller("dp", plate, target, tolerance_mm=tol),
                  np.broadcast_to(np.array(start), (rollouts, 1, 2)).copy(), target, tol, EVAL_MAX_PLAYS,
                  rng=np.random.default_rng(1))
    return float(np.median(res.plays[res.success])) if res.success.any() else float("nan")


def table(results: list[dict], plates: list[str], agents: list[str], budgets: list[int], seeds: list[int],
          dp: dict[str, float]) -> str:
    """The Markdown table: per plate, budget and agent, the success of every seed and the median plays."""
    lines = ["| plate | plays (episodes) | agent | " + " | ".join(f"seed {s}" for s in seeds)
             + " | min success | median plays / DP |", "|" + " --- |" * (len(seeds) + 5)]
    for p in plates:
        for b in budgets:
            for a in agents:
                rows = sorted((r for r in results if (r["plate"], r["budget"], r["agent"]) == (p, b, a)),
                              key=lambda r: r["seed"])
                if not rows:
                    continue
                cells = [f"{r['final']['success_rate']:.0%}" + (f", {r['final']['median_plays']:.0f}"
                                                               if r["final"]["success_rate"] > 0 else "")
                         for r in rows]
                plays = [r["final"]["median_plays"] for r in rows if r["final"]["success_rate"] > 0]
                ratio = f"{np.median(plays) / dp[p]:.2f}" if plays else "-"
                lines.append(f"| {p} | {b:,} ({b // EPISODE_PLAYS}) | {a} | " + " | ".join(cells)
                             + f" | {min(r['final']['success_rate'] for r in rows):.0%} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="dqn,ppo,tabular,plan,nfq")
    parser.add_argument("--budgets", default="2200,22000", help="plays of training per run (comma-separated)")
    parser.add_argument("--plates", default="ref0,ref1,ref2,ref3,ref4,real")
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--rollouts", type=int, default=50)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="ref0 only, seeds 0,1, 2,200 plays, 20 rollouts")
    parser.add_argument("--json", metavar="FILE", help="also write every result as JSON")
    args = parser.parse_args(argv)
    if args.quick:
        args.plates, args.seeds, args.budgets, args.rollouts = "ref0", "0,1", "2200", 20
    from learn import SHARED

    agents = args.agents.split(",")
    budgets = [int(b) for b in args.budgets.split(",")]
    plates = [p for p in args.plates.split(",") if p != "real" or SHARED.exists()]
    seeds = [int(s) for s in args.seeds.split(",")]
    folder = Path(tempfile.mkdtemp(prefix="chladni-peers-"))
    paths = {name: _plate_path(name, folder) for name in plates}
    jobs = [(paths[p], p, a, s, b, args.rollouts, "one") for b in budgets for p in plates for a in agents
            for s in seeds]
    print(f"load average before: {', '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores "
          f"(shared machine)", flush=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(_run, jobs))
        dp = dict(zip(plates, pool.map(_dp_plays, [paths[p] for p in plates], [args.rollouts] * len(plates)),
                      strict=True))
    print(f"one-particle task {TASKS['one']}; greedy rollouts: {args.rollouts} of at most 300 plays (success, "
          f"median plays); DP median plays: " + ", ".join(f"{p} {v:.0f}" for p, v in dp.items()))
    print(table(results, plates, agents, budgets, seeds, dp))
    print("\nmean training seconds per run: " + ", ".join(
        f"{a} {b:,}: {np.mean([r['train_s'] for r in results if (r['agent'], r['budget']) == (a, b)]):.1f}"
        for b in budgets for a in agents))
    print(f"wall {time.perf_counter() - t0:.0f} s; load average after: "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "dp_median_plays": dp}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
