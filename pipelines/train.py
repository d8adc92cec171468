"""Learn a note-playing policy by Neural Fitted Q iteration from interaction with a simulated plate.

The plate model is used only to build the simulator (chladni/PlateManipulation-v0) the learner interacts with;
the learner sees observations, rewards and episode ends, never the model. --algo nfq (default) is the reliable
RBF variant, --algo nfq-mlp its measured MLP alternative, --algo nfq-paper the lab's published Algorithm 1 (see
docs/learning.md; --set KEY=VALUE sets a field of the algorithm's configuration). Training episodes start
anywhere in the box between start and target (the paper's protocol); every --eval-every episodes the greedy
policy is rolled out from --start. RUN_DIR receives policy.json + policy.pt (the policy),
learning_log.parquet (one row per episode) and q_snapshots.pt (weights after selected episodes, for the report).

An existing RUN_DIR is refused unless --force, and replaced only once the new run is complete. The run is
trained in RUN_DIR.partial beside it, which keeps its options and a checkpoint every --checkpoint-every episodes;
after an interrupt (Ctrl-C, SIGTERM, a crash) `chladni train --resume RUN_DIR` continues from the last
checkpoint with the run's own options and gives exactly the numbers of an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Any

from ._common import check_minimums, default_of, positions, positive_float

logger = logging.getLogger(__name__)

#: Columns of RUN_DIR/learning_log.parquet.
LOG_COLUMNS = ("episode", "return_mm", "plays", "success", "n_transitions", "delta_q", "epsilon",
               "eval_success_rate", "eval_return_60", "eval_median_plays")
#: Episodes after which the weights are kept in q_snapshots.pt (the paper's Fig. 4a and 5).
SNAPSHOT_EPISODES = (1, 5, 10, 20, 50, 100, 150, 200, 500, 1000, 2000, 5000)
#: Keys of the options a run keeps in RUN_DIR.partial/training.json (everything that decides its numbers).
_OPTION_KEYS = ("model_sha256", "algo", "config", "episodes", "seed", "start", "target", "tolerance_mm", "max_plays",
                "start_mode", "eval_every", "eval_rollouts", "eval_max_plays")
#: Options (argparse dests) that decide a run's numbers: a resumed run keeps its own and refuses others.
RUN_OPTIONS = ("model", "start", "target", "tolerance_mm", "episodes", "algo", "max_plays", "start_mode",
               "eval_every", "eval_rollouts", "eval_max_plays", "set", "seed")


def _setting(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"value of {key} must be JSON (number, true/false, list), "
                                         f"got {value!r}") from None


class _Given(argparse.Action):
    """Store an option's value and note in ``args.given`` that it was given on the command line (a resumed run
    refuses a given option that differs from its own; one left at its default is simply not used)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, values)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


class _GivenAppend(_Given):
    """:class:`_Given` for a repeatable option (a new list: the default is never changed in place)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        super().__call__(parser, namespace, [*(getattr(namespace, self.dest, None) or []), values], option_string)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from chladni_models.learning import ALGORITHMS, DEFAULT_ALGORITHM, train
    from chladni_models.policy import CHECKPOINT_EVERY
    from chladni_models.task import START_MODES, TOLERANCE_MM, TRAIN_MAX_PLAYS

    episodes = ", ".join(f"{a.default_episodes} for {a.name}" for a in ALGORITHMS.values())
    algos = "; ".join(f"{a.name}: {a.summary}" for a in ALGORITHMS.values())
    eval_every, eval_rollouts, eval_max_plays = (default_of(train, k)
                                                 for k in ("eval_every", "eval_rollouts", "eval_max_plays"))
    parser.add_argument("--model", action=_Given, metavar="PLATE.parquet",
                        help="plate model to simulate (required unless --resume)")
    parser.add_argument("--start", type=positions, action=_Given, metavar="X,Y[;X,Y...]",
                        help="start position of each particle, mm (required unless --resume)")
    parser.add_argument("--target", type=positions, action=_Given, metavar="X,Y[;X,Y...]",
                        help="target of each particle, mm (required unless --resume)")
    parser.add_argument("--tolerance-mm", type=positive_float, default=TOLERANCE_MM, action=_Given,
                        help=f"arrival radius, mm (default: {TOLERANCE_MM:g})")
    parser.add_argument("--episodes", type=int, default=None, action=_Given,
                        help=f"training episodes (default: {episodes})")
    parser.add_argument("--algo", choices=list(ALGORITHMS), default=DEFAULT_ALGORITHM, action=_Given,
                        help=f"learner (default: {DEFAULT_ALGORITHM}); {algos}")
    parser.add_argument("--max-plays", type=int, default=TRAIN_MAX_PLAYS, action=_Given,
                        help=f"plays per training episode (default: {TRAIN_MAX_PLAYS})")
    parser.add_argument("--start-mode", choices=START_MODES, default="box", action=_Given,
                        help="training starts (default: box, uniform between start and target)")
    parser.add_argument("--eval-every", type=int, default=eval_every, action=_Given,
                        help=f"greedy evaluation every N episodes and after the last (0: none; default: {eval_every})")
    parser.add_argument("--eval-rollouts", type=int, default=eval_rollouts, action=_Given,
                        help=f"rollouts per evaluation (default: {eval_rollouts})")
    parser.add_argument("--eval-max-plays", type=int, default=eval_max_plays, action=_Given,
                        help=f"plays per evaluation rollout (default: {eval_max_plays})")
    parser.add_argument("--set", type=_setting, action=_GivenAppend, default=[], metavar="KEY=VALUE",
                        help="override a field of the algorithm's configuration (repeatable), e.g. --set "
                             "rbf_ridge=0.1")
    parser.add_argument("--seed", type=int, default=0, action=_Given, help="random seed (default: 0)")
    parser.add_argument("--out", metavar="RUN_DIR",
                        help="output folder (required unless --resume); refused if it exists, unless --force")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing RUN_DIR (only once the new run is complete)")
    parser.add_argument("--checkpoint-every", type=int, default=CHECKPOINT_EVERY, metavar="N",
                        help=f"save a checkpoint in RUN_DIR.partial every N episodes and after the last (0: none; "
                             f"default: {CHECKPOINT_EVERY})")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue the interrupted run RUN_DIR from the last checkpoint in RUN_DIR.partial, "
                             "with its own options (options given as well must agree with them)")


def _shown(name: str, value: Any) -> str:
    """An option's value as it is typed (positions as x,y;x,y)."""
    if name in ("start", "target"):
        return ";".join(",".join(f"{v:g}" for v in p) for p in value)
    return str(value)


def _conflicts(args: argparse.Namespace, options: dict[str, Any], where: Any) -> None:
    """Refuse options given with --resume that differ from the run's own (raises InputError naming ``where``)."""
    from chladni_models.errors import InputError
    from chladni_models.learning import config_from_dict, config_to_dict

    given = getattr(args, "given", set())
    wrong = []
    for name in RUN_OPTIONS:
        if name not in given or name in ("model", "set"):
            continue
        value = getattr(args, name)
        if name in ("start", "target"):
            value = [[float(v) for v in p] for p in value]
        if value != options[name]:
            wrong.append(f"--{name.replace('_', '-')} {_shown(name, value)} (the run has "
                         f"{_shown(name, options[name])})")
    if "set" in given:
        try:
            values = config_to_dict(config_from_dict(options["algo"], dict(args.set)))
        except (ValueError, TypeError) as exc:
            raise InputError(None, f"--set: {exc}") from None
        wrong += [f"--set {key}={json.dumps(values[key])} (the run has {json.dumps(options['config'][key])})"
                  for key, _ in args.set if values[key] != options["config"][key]]
    if wrong:
        raise InputError(where, f"a resumed run keeps its own options: {'; '.join(wrong)}; drop them, or train a "
                                f"new run")


def _fresh(args: argparse.Namespace) -> dict[str, Any]:
    """Check and gather a new run's options before any work; returns the job (see :func:`run`)."""
    from pathlib import Path

    import numpy as np

    from chladni_models.errors import InputError
    from chladni_models.fileio import check_output_folder, sha256_file
    from chladni_models.learning import ALGORITHMS, config_from_dict, config_to_dict
    from chladni_models.plate_model import PlateModel
    from chladni_models.policy import partial_path

    missing = [f"--{n}" for n in ("model", "start", "target", "out") if getattr(args, n) is None]
    if missing:
        raise InputError(None, f"{', '.join(missing)} required (or --resume RUN_DIR to continue an interrupted run)")
    out = check_output_folder(args.out, force=args.force)  # a mistyped --out fails now, not after the training
    partial = partial_path(out)
    if partial.exists() and not partial.is_dir():
        raise InputError(partial, f"is a file where chladni train builds {out}: move it away")
    if partial.exists():
        raise InputError(partial, f"holds an interrupted run of {out}: continue it with chladni train --resume "
                                  f"{out}, or delete it to start over")
    episodes = args.episodes if args.episodes is not None else ALGORITHMS[args.algo].default_episodes
    check_minimums(("--episodes", episodes, 1), ("--max-plays", args.max_plays, 1),
                   ("--eval-every", args.eval_every, 0), ("--eval-rollouts", args.eval_rollouts, 1),
                   ("--eval-max-plays", args.eval_max_plays, 1))
    if len(args.start) != len(args.target):
        raise InputError(None, f"--start has {len(args.start)} positions but --target has {len(args.target)}")
    try:
        config = config_from_dict(args.algo, dict(args.set))
    except (ValueError, TypeError) as exc:
        raise InputError(None, f"--set: {exc}") from None
    model_path = Path(args.model)
    model = PlateModel.read(model_path)  # only to build the simulator (and to fail early on a bad file)
    width, height = model.plate_size_mm
    for name, pts in (("--start", args.start), ("--target", args.target)):
        if not np.all((np.asarray(pts) >= 0) & (np.asarray(pts) <= (width, height))):
            raise InputError(None, f"{name} positions must lie on the {width:g}x{height:g} mm plate")
    options = {"model_sha256": sha256_file(model_path), "algo": args.algo, "config": config_to_dict(config),
               "episodes": episodes, "seed": args.seed, "start": args.start, "target": args.target,
               "tolerance_mm": args.tolerance_mm, "max_plays": args.max_plays, "start_mode": args.start_mode,
               "eval_every": args.eval_every, "eval_rollouts": args.eval_rollouts,
               "eval_max_plays": args.eval_max_plays}
    # As JSON gives it back: a resumed run compares its checkpoint's options with those read from training.json.
    options = json.loads(json.dumps(options))
    return {"out": out, "partial": partial, "force": args.force, "model": model, "model_path": model_path,
            "options": options, "resumed": []}


def _resumed(args: argparse.Namespace) -> dict[str, Any]:
    """Check and gather an interrupted run's options (from RUN_DIR.partial/training.json) before any work."""
    from pathlib import Path

    from chladni_models.errors import InputError
    from chladni_models.fileio import check_output_folder, sha256_file
    from chladni_models.learning import config_from_dict
    from chladni_models.plate_model import PlateModel
    from chladni_models.policy import POLICY_FILE, TRAINING_FILE, locate_model, partial_path, read_training

    out = Path(args.resume)
    if args.out is not None and Path(args.out) != out:
        raise InputError(None, f"--out {args.out} and --resume {args.resume}: a resumed run is built where it was "
                               f"started; give only --resume")
    partial = partial_path(out)
    if not partial.is_dir():
        if partial.exists():
            raise InputError(partial, "is a file, not an interrupted run")
        finished = f" ({out} is a finished run)" if (out / POLICY_FILE).is_file() else ""
        raise InputError(out, f"nothing to resume: no interrupted run at {partial}{finished}")
    doc = read_training(partial)
    where = partial / TRAINING_FILE
    options = doc["options"]
    missing = [k for k in _OPTION_KEYS if k not in options]
    if missing:
        raise InputError(where, f"corrupt run options (no {', '.join(missing)})")
    try:
        config_from_dict(options["algo"], options["config"])
        _conflicts(args, options, where)
        if args.model is not None:
            model_path = Path(args.model)
            if not model_path.is_file():
                raise InputError(model_path, "no such file")
            if sha256_file(model_path) != options["model_sha256"]:
                raise InputError(where, f"a resumed run keeps its own options: --model {args.model} is not the "
                                        f"plate model the run was trained on (another sha256)")
        else:
            model_path = locate_model(doc["model"], partial, where)
        force = bool(doc.get("force")) or args.force
        resumed = [int(e) for e in doc.get("resumed_after_episodes", [])]
    except InputError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(where, f"corrupt run options ({type(exc).__name__}: {exc})") from None
    if (out / POLICY_FILE).is_file() and not force:
        raise InputError(partial, f"is left over beside the finished run {out}: delete it, or give --force to "
                                  f"rebuild {out} from it")
    check_output_folder(out, force=force)  # still writable? (RUN_DIR may have appeared since the run started)
    return {"out": out, "partial": partial, "force": force, "model": PlateModel.read(model_path),
            "model_path": model_path, "options": options, "resumed": resumed}


def _blas_threads(limit: int) -> Any:
    """A context that runs BLAS on ``limit`` threads (threadpoolctl's), or does nothing without threadpoolctl.

    The learners' matrices are small (an RBF update is a few 200x200 products per note): OpenBLAS's threads only
    add hand-overs, and on the 2-core machine they made 200 episodes 2.5-6 times slower. One thread also makes
    the numbers independent of the core count: for several particles two threads sum in another order and the
    last bits differ (docs/benchmarks.md).
    """
    import contextlib

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        logger.info("threadpoolctl is not installed: BLAS keeps its own thread count (training is slower)")
        return contextlib.nullcontext()
    return threadpool_limits(limits=limit, user_api="blas")


def run(args: argparse.Namespace) -> int:
    import shutil
    import sys
    from pathlib import Path

    import gymnasium
    import numpy as np
    import pandas as pd
    import torch

    import chladni_models.envs  # noqa: F401  (registers the environment)
    from chladni_models.errors import InputError
    from chladni_models.fileio import atomic_folder, provenance, write_parquet_table
    from chladni_models.learning import TrainingState, config_from_dict, train
    from chladni_models.policy import (
        CHECKPOINT_FILE,
        load_checkpoint,
        model_record,
        save_checkpoint,
        save_policy,
        save_snapshots,
        training_lock,
        write_training,
    )
    from chladni_models.task import Task

    if args.checkpoint_every < 0:
        raise InputError(None, f"--checkpoint-every must be 0 (none) or more, got {args.checkpoint_every}")
    job = _resumed(args) if args.resume is not None else _fresh(args)
    out, partial, options, model, model_path = (job[k] for k in ("out", "partial", "options", "model", "model_path"))
    if args.resume is None:
        partial.parent.mkdir(parents=True, exist_ok=True)
        try:
            partial.mkdir()
        except FileExistsError:
            raise InputError(partial, "is being created by another chladni train") from None
        except OSError as exc:
            raise InputError(partial, f"cannot write ({exc.strerror or exc})") from None
    try:
        with training_lock(partial):
            state = load_checkpoint(partial, options) if args.resume is not None else None
            if args.resume is not None:
                job["resumed"].append(0 if state is None else state.episode)
            record = model_record(model_path, partial, options["model_sha256"])
            write_training(partial, {"run": out.name, "model": record, "options": options, "force": job["force"],
                                     "checkpoint_every": args.checkpoint_every,
                                     "resumed_after_episodes": job["resumed"]})
            if args.resume is not None:
                done = "no checkpoint yet: training from the first episode" if state is None else (
                    f"continuing after episode {state.episode} of {options['episodes']}")
                print(f"{out}: resuming {partial} ({done})", file=sys.stderr)
            algo, episodes, seed = options["algo"], options["episodes"], options["seed"]
            env_kwargs = {"start": options["start"], "target": options["target"],
                          "tolerance_mm": options["tolerance_mm"]}
            config = config_from_dict(algo, options["config"])
            torch.set_num_threads(1)  # tiny networks: threads only add overhead and make timings erratic
            env = gymnasium.make("chladni/PlateManipulation-v0", model=model, max_episode_steps=options["max_plays"],
                                 start_mode=options["start_mode"], **env_kwargs)
            eval_env = gymnasium.make("chladni/PlateManipulation-v0", model=model,
                                      max_episode_steps=options["eval_max_plays"], start_mode="fixed", **env_kwargs)
            task = Task.from_env(env, options["target"], options["tolerance_mm"], start_mm=options["start"])
            saved = [0 if state is None else state.episode]

            def checkpoint(st: TrainingState) -> None:
                save_checkpoint(partial, st, options)
                saved[0] = st.episode

            try:
                with _blas_threads(1):
                    result = train(env, task, config, episodes, seed, max_plays=options["max_plays"], eval_env=eval_env,
                                   eval_every=options["eval_every"], eval_rollouts=options["eval_rollouts"],
                                   eval_max_plays=options["eval_max_plays"], snapshot_episodes=SNAPSHOT_EPISODES,
                                   progress=True, checkpoint_every=args.checkpoint_every, on_checkpoint=checkpoint,
                                   resume=state)
            except KeyboardInterrupt:
                kept = f"the run up to episode {saved[0]}" if saved[0] else "the run's options (no checkpoint yet)"
                print(f"{out}: stopped; {partial} keeps {kept}: continue with chladni train --resume {out}",
                      file=sys.stderr)
                raise
            except ValueError as exc:  # a checkpoint that does not fit this learner or task
                raise InputError(partial / CHECKPOINT_FILE, f"cannot resume from it ({exc})") from None

            rows = []
            for rec in result.log:
                cp = result.checkpoints.get(rec.episode)
                rows.append({"episode": rec.episode, "return_mm": rec.return_, "plays": rec.plays,
                             "success": rec.success, "n_transitions": rec.n_transitions, "delta_q": rec.delta_q,
                             "epsilon": rec.epsilon,
                             "eval_success_rate": np.nan if cp is None else cp.success_rate,
                             "eval_return_60": np.nan if cp is None else cp.return_60,
                             "eval_median_plays": np.nan if cp is None else cp.median_plays})
            frame = pd.DataFrame(rows, columns=list(LOG_COLUMNS))
            model_abs = str(Path(model_path).resolve())
            parameters = {"model": model_abs, "algo": algo, "config": options["config"], "episodes": episodes,
                          "max_plays": options["max_plays"], "start_mode": options["start_mode"],
                          "eval_every": options["eval_every"], "eval_rollouts": options["eval_rollouts"],
                          "eval_max_plays": options["eval_max_plays"], "seed": seed, **env_kwargs}
            if job["resumed"]:
                parameters["resumed_after_episodes"] = job["resumed"]
            prov = provenance("chladni train", parameters, [model_abs], [model.provenance])
            env_doc = {**env_kwargs, "model": model_record(model_path, out, options["model_sha256"]),
                       "max_episode_steps": options["max_plays"], "start_mode": options["start_mode"]}
            with atomic_folder(out, force=job["force"]) as tmp:
                write_parquet_table(frame, tmp / "learning_log.parquet",
                                    {"table": "learning_log", "columns": list(LOG_COLUMNS), "provenance": prov})
                save_snapshots(tmp, result.q_snapshots)
                checkpoints = {str(k): v.as_dict() for k, v in result.checkpoints.items()}
                save_policy(tmp, result.learner, seed=seed, episodes=episodes, env=env_doc, provenance=prov,
                            extra={"checkpoints": checkpoints}, home=out)
            shutil.rmtree(partial, ignore_errors=True)
    except InputError:
        # A fresh run that failed (a full disk, say) before its first checkpoint has nothing worth resuming.
        if args.resume is None and not (partial / CHECKPOINT_FILE).exists():
            shutil.rmtree(partial, ignore_errors=True)
        raise
    summary = f"{out}: {algo}, {episodes} episodes, {len(result.learner.data)} transitions"
    if result.checkpoints:
        last = result.checkpoints[max(result.checkpoints)]
        summary += (f"; greedy evaluation ({options['eval_rollouts']} rollouts): success {last.success_rate:.0%}, "
                    f"median plays {last.median_plays:.0f}, return over 60 plays {last.return_60:.1f} mm")
    else:
        summary += "; no greedy evaluation (--eval-every 0)"
    print(summary)
    return 0
