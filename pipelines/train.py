"""Learn a note-playing policy by Neural Fitted Q iteration from interaction with a simulated plate.

The plate model is used only to build the simulator (chladni/PlateManipulation-v0) the learner interacts with;
the learner sees observations, rewards and episode ends, never the model. --algo nfq (default) is the reliable
RBF variant, --algo nfq-mlp its measured MLP alternative, --algo nfq-paper the lab's published Algorithm 1 (see
docs/learning.md; --set KEY=VALUE sets a field of the algorithm's configuration). Training episodes start
anywhere in the box between start and target (the paper's protocol); every --eval-every episodes the greedy
policy is rolled out from --start. RUN_DIR receives policy.json + policy.pt (the policy),
learning_log.parquet (one row per episode) and q_snapshots.pt (weights after selected episodes, for the report).
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Any

from ._common import default_of, positions, positive_float

logger = logging.getLogger(__name__)

#: Columns of RUN_DIR/learning_log.parquet.
LOG_COLUMNS = ("episode", "return_mm", "plays", "success", "n_transitions", "delta_q", "epsilon",
               "eval_success_rate", "eval_return_60", "eval_median_plays")
#: Episodes after which the weights are kept in q_snapshots.pt (the paper's Fig. 4a and 5).
SNAPSHOT_EPISODES = (1, 5, 10, 20, 50, 100, 150, 200, 500, 1000, 2000, 5000)


def _setting(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"value of {key} must be JSON (number, true/false, list), "
                                         f"got {value!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.learning import ALGORITHMS, DEFAULT_ALGORITHM, train
    from chladni_models.task import START_MODES, TOLERANCE_MM, TRAIN_MAX_PLAYS

    episodes = ", ".join(f"{a.default_episodes} for {a.name}" for a in ALGORITHMS.values())
    algos = "; ".join(f"{a.name}: {a.summary}" for a in ALGORITHMS.values())
    eval_every, eval_rollouts, eval_max_plays = (default_of(train, k)
                                                 for k in ("eval_every", "eval_rollouts", "eval_max_plays"))
    parser.add_argument("--model", required=True, metavar="PLATE.parquet", help="plate model to simulate")
    parser.add_argument("--start", type=positions, required=True, metavar="X,Y[;X,Y...]",
                        help="start position of each particle, mm")
    parser.add_argument("--target", type=positions, required=True, metavar="X,Y[;X,Y...]",
                        help="target of each particle, mm")
    parser.add_argument("--tolerance-mm", type=positive_float, default=TOLERANCE_MM,
                        help=f"arrival radius, mm (default: {TOLERANCE_MM:g})")
    parser.add_argument("--episodes", type=int, default=None, help=f"training episodes (default: {episodes})")
    parser.add_argument("--algo", choices=list(ALGORITHMS), default=DEFAULT_ALGORITHM,
                        help=f"learner (default: {DEFAULT_ALGORITHM}); {algos}")
    parser.add_argument("--max-plays", type=int, default=TRAIN_MAX_PLAYS,
                        help=f"plays per training episode (default: {TRAIN_MAX_PLAYS})")
    parser.add_argument("--start-mode", choices=START_MODES, default="box",
                        help="training starts (default: box, uniform between start and target)")
    parser.add_argument("--eval-every", type=int, default=eval_every,
                        help=f"greedy evaluation every N episodes (default: {eval_every})")
    parser.add_argument("--eval-rollouts", type=int, default=eval_rollouts,
                        help=f"rollouts per evaluation (default: {eval_rollouts})")
    parser.add_argument("--eval-max-plays", type=int, default=eval_max_plays,
                        help=f"plays per evaluation rollout (default: {eval_max_plays})")
    parser.add_argument("--set", type=_setting, action="append", default=[], metavar="KEY=VALUE",
                        help="override a field of the algorithm's configuration (repeatable), e.g. --set "
                             "rbf_ridge=0.1")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="output folder")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import gymnasium
    import numpy as np
    import pandas as pd
    import torch

    import chladni_models.envs  # noqa: F401  (registers the environment)
    from chladni_models.errors import InputError
    from chladni_models.fileio import atomic_path, provenance, write_parquet_table
    from chladni_models.learning import ALGORITHMS, config_from_dict, config_to_dict, train
    from chladni_models.plate_model import PlateModel
    from chladni_models.policy import save_policy
    from chladni_models.task import Task

    episodes = args.episodes if args.episodes is not None else ALGORITHMS[args.algo].default_episodes
    for name, value in (("--episodes", episodes), ("--max-plays", args.max_plays),
                        ("--eval-every", args.eval_every), ("--eval-rollouts", args.eval_rollouts),
                        ("--eval-max-plays", args.eval_max_plays)):
        if value < 1:
            raise InputError(None, f"{name} must be at least 1, got {value}")
    if len(args.start) != len(args.target):
        raise InputError(None, f"--start has {len(args.start)} positions but --target has {len(args.target)}")
    try:
        config = config_from_dict(args.algo, dict(args.set))
    except (ValueError, TypeError) as exc:
        raise InputError(None, f"--set: {exc}") from None
    model = PlateModel.read(args.model)  # only to build the simulator (and to fail early on a bad file)
    width, height = model.plate_size_mm
    for name, pts in (("--start", args.start), ("--target", args.target)):
        if not np.all((np.asarray(pts) >= 0) & (np.asarray(pts) <= (width, height))):
            raise InputError(None, f"{name} positions must lie on the {width:g}x{height:g} mm plate")

    torch.set_num_threads(1)  # tiny networks: threads only add overhead and make timings erratic
    env_kwargs = {"start": [list(p) for p in args.start], "target": [list(p) for p in args.target],
                  "tolerance_mm": args.tolerance_mm}
    env = gymnasium.make("chladni/PlateManipulation-v0", model=model, max_episode_steps=args.max_plays,
                         start_mode=args.start_mode, **env_kwargs)
    eval_env = gymnasium.make("chladni/PlateManipulation-v0", model=model, max_episode_steps=args.eval_max_plays,
                              start_mode="fixed", **env_kwargs)
    task = Task.from_env(env, args.target, args.tolerance_mm, start_mm=args.start)
    result = train(env, task, config, episodes, args.seed, max_plays=args.max_plays, eval_env=eval_env,
                   eval_every=args.eval_every, eval_rollouts=args.eval_rollouts,
                   eval_max_plays=args.eval_max_plays, snapshot_episodes=SNAPSHOT_EPISODES, progress=True)

    rows = []
    for rec in result.log:
        cp = result.checkpoints.get(rec.episode)
        rows.append({"episode": rec.episode, "return_mm": rec.return_, "plays": rec.plays, "success": rec.success,
                     "n_transitions": rec.n_transitions, "delta_q": rec.delta_q, "epsilon": rec.epsilon,
                     "eval_success_rate": np.nan if cp is None else cp.success_rate,
                     "eval_return_60": np.nan if cp is None else cp.return_60,
                     "eval_median_plays": np.nan if cp is None else cp.median_plays})
    frame = pd.DataFrame(rows, columns=list(LOG_COLUMNS))
    parameters = {"model": str(args.model), "algo": args.algo, "config": config_to_dict(config),
                  "episodes": episodes, "max_plays": args.max_plays, "start_mode": args.start_mode,
                  "eval_every": args.eval_every, "eval_rollouts": args.eval_rollouts,
                  "eval_max_plays": args.eval_max_plays, "seed": args.seed, **env_kwargs}
    prov = provenance("chladni train", parameters, [args.model], [model.provenance])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_parquet_table(frame, out / "learning_log.parquet",
                        {"table": "learning_log", "columns": list(LOG_COLUMNS), "provenance": prov})
    with atomic_path(out / "q_snapshots.pt") as tmp:
        torch.save(result.q_snapshots, tmp)
    env_doc = {**env_kwargs, "model": str(args.model), "max_episode_steps": args.max_plays,
               "start_mode": args.start_mode}
    save_policy(out, result.learner, seed=args.seed, episodes=episodes, env=env_doc, provenance=prov,
                extra={"checkpoints": {str(k): v.as_dict() for k, v in result.checkpoints.items()}})
    last = result.checkpoints[max(result.checkpoints)]
    print(f"{out}: {args.algo}, {episodes} episodes, {len(result.learner.data)} transitions; greedy evaluation "
          f"({args.eval_rollouts} rollouts): success {last.success_rate:.0%}, median plays "
          f"{last.median_plays:.0f}, return over 60 plays {last.return_60:.1f} mm")
    return 0
