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

from ._common import check_minimums, positions, positive_float, random_seed, show_progress

logger = logging.getLogger(__name__)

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
    from chladni_models.core.task import START_MODES
    from chladni_models.learning import ALGORITHMS, DEFAULT_ALGORITHM
    from chladni_models.runs.folder import CHECKPOINT_EVERY
    from chladni_models.runs.spec import MAX_EVAL_ROLLOUTS, RunSpec

    episodes = ", ".join(f"{a.default_episodes} for {a.name}" for a in ALGORITHMS.values())
    algos = "; ".join(f"{a.name}: {a.summary}" for a in ALGORITHMS.values())
    eval_every, eval_rollouts, eval_max_plays = RunSpec.eval_every, RunSpec.eval_rollouts, RunSpec.eval_max_plays
    tolerance_mm, max_plays, start_mode = RunSpec.tolerance_mm, RunSpec.max_plays, RunSpec.start_mode
    parser.add_argument("--model", action=_Given, metavar="PLATE.parquet",
                        help="plate model to simulate (required unless --resume)")
    parser.add_argument("--start", type=positions, action=_Given, metavar="X,Y[;X,Y...]",
                        help="start position of each particle, mm (required unless --resume)")
    parser.add_argument("--target", type=positions, action=_Given, metavar="X,Y[;X,Y...]",
                        help="target of each particle, mm (required unless --resume)")
    parser.add_argument("--tolerance-mm", type=positive_float, default=tolerance_mm, action=_Given,
                        help=f"arrival radius, mm (default: {tolerance_mm:g})")
    parser.add_argument("--episodes", type=int, default=None, action=_Given,
                        help=f"training episodes (default: {episodes})")
    parser.add_argument("--algo", choices=list(ALGORITHMS), default=DEFAULT_ALGORITHM, action=_Given,
                        help=f"learner (default: {DEFAULT_ALGORITHM}); {algos}")
    parser.add_argument("--max-plays", type=int, default=max_plays, action=_Given,
                        help=f"plays per training episode (default: {max_plays})")
    parser.add_argument("--start-mode", choices=START_MODES, default=start_mode, action=_Given,
                        help=f"training starts (default: {start_mode}; box: uniform between start and target)")
    parser.add_argument("--eval-every", type=int, default=eval_every, action=_Given,
                        help=f"greedy evaluation every N episodes and after the last (0: none; default: {eval_every})")
    parser.add_argument("--eval-rollouts", type=int, default=eval_rollouts, action=_Given,
                        help=f"rollouts per evaluation, at most {MAX_EVAL_ROLLOUTS:,} (default: {eval_rollouts})")
    parser.add_argument("--eval-max-plays", type=int, default=eval_max_plays, action=_Given,
                        help=f"plays per evaluation rollout (default: {eval_max_plays})")
    parser.add_argument("--set", type=_setting, action=_GivenAppend, default=[], metavar="KEY=VALUE",
                        help="override a field of the algorithm's configuration (repeatable), e.g. --set "
                             "rbf_ridge=0.1")
    parser.add_argument("--seed", type=random_seed, default=0, action=_Given, help="random seed (default: 0)")
    parser.add_argument("--out", metavar="RUN_DIR",
                        help="output folder (required unless --resume); refused if it exists, unless --force")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing RUN_DIR (only once the new run is complete)")
    parser.add_argument("--checkpoint-every", type=int, default=CHECKPOINT_EVERY, metavar="N",
                        help=f"save a checkpoint in RUN_DIR.partial every N episodes and after the last (0: none; "
                             f"default: {CHECKPOINT_EVERY})")
    parser.add_argument("--rig", metavar="RIG.json",
                        help="learn on the rig of RIG.json (docs/rig.md: a real plate through its camera and signal "
                             "output, or a virtual rig) instead of a simulation of --model; --model is still the "
                             "plate model of the run's record and of chladni evaluate. Give it again with --resume")
    parser.add_argument("--session", metavar="SESSION_DIR",
                        help="with --rig: record the rig session into this new folder (default: "
                             "rig-sessions/train-<run>-<UTC time>); chladni fit-video refits the plate from it")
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
    from chladni_models.core.errors import InputError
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


def _fresh(args: argparse.Namespace) -> Any:
    """Check a new run's options before any work; returns the :class:`~chladni_models.runs.training.TrainingRun`."""
    from chladni_models.core.errors import InputError
    from chladni_models.core.fileio import check_output_folder
    from chladni_models.learning import ALGORITHMS, config_from_dict
    from chladni_models.plates.model import PlateModel
    from chladni_models.runs.spec import MAX_EVAL_ROLLOUTS
    from chladni_models.runs.training import check_positions, new_run

    missing = [f"--{n}" for n in ("model", "start", "target", "out") if getattr(args, n) is None]
    if missing:
        raise InputError(None, f"{', '.join(missing)} required (or --resume RUN_DIR to continue an interrupted run)")
    check_output_folder(args.out, force=args.force)  # a mistyped --out fails now, not after the training
    episodes = args.episodes if args.episodes is not None else ALGORITHMS[args.algo].default_episodes
    check_minimums(("--episodes", episodes, 1), ("--max-plays", args.max_plays, 1),
                   ("--eval-every", args.eval_every, 0), ("--eval-rollouts", args.eval_rollouts, 1),
                   ("--eval-max-plays", args.eval_max_plays, 1))
    check_positions(args.start, args.target, names=("--start", "--target"))
    if args.eval_rollouts > MAX_EVAL_ROLLOUTS:
        raise InputError(None, f"--eval-rollouts must be at most {MAX_EVAL_ROLLOUTS:,} (they are played together), "
                               f"got {args.eval_rollouts}")
    try:
        config_from_dict(args.algo, dict(args.set))
    except (ValueError, TypeError) as exc:
        raise InputError(None, f"--set: {exc}") from None
    model = PlateModel.read(args.model)  # only to build the simulator (and to fail early on a bad file)
    check_positions(args.start, args.target, model, names=("--start", "--target"))
    return new_run(args.out, args.model, args.start, args.target, algo=args.algo, settings=dict(args.set),
                   episodes=episodes, seed=args.seed, tolerance_mm=args.tolerance_mm, max_plays=args.max_plays,
                   start_mode=args.start_mode, eval_every=args.eval_every, eval_rollouts=args.eval_rollouts,
                   eval_max_plays=args.eval_max_plays, force=args.force, checkpoint_every=args.checkpoint_every,
                   model=model)


def _resumed(args: argparse.Namespace) -> Any:
    """Check an interrupted run's options (from RUN_DIR.partial/training.json) before any work."""
    from pathlib import Path

    from chladni_models.core.errors import InputError
    from chladni_models.runs.training import interrupted_run

    if args.out is not None and Path(args.out) != Path(args.resume):
        raise InputError(None, f"--out {args.out} and --resume {args.resume}: a resumed run is built where it was "
                               f"started; give only --resume")
    return interrupted_run(args.resume, model_path=args.model, force=args.force,
                           checkpoint_every=args.checkpoint_every,
                           check=lambda options, where: _conflicts(args, options, where))


def _rig_envs(args: argparse.Namespace, job: Any, stack: Any) -> Any:
    """The environments of a run on ``--rig`` (None without it): the rig is opened when training first asks for an
    environment (after every check), and closed by ``stack``."""
    from pathlib import Path

    from chladni_models.core.errors import InputError
    from chladni_models.core.notes import check_same_notes
    from chladni_models.rig import open_rig, read_rig_config
    from chladni_models.runs.training import rig_envs

    from ._common import rig_session

    if args.rig is None:
        if args.session is not None:
            raise InputError(None, "--session is for a run on a rig: give --rig RIG.json too")
        return None
    config = read_rig_config(args.rig)
    check_same_notes(config.notes, job.model.notes, source=args.rig, what="the rig plays",
                     other=f"the plate model {Path(args.model).name} has")
    session = rig_session(args.session, f"train-{Path(job.out).name}")
    factory = None

    def make_env(*, start_mode: str, max_plays: int) -> Any:
        nonlocal factory
        if factory is None:
            rig = stack.enter_context(open_rig(config, session=session, home_model=job.model))
            if rig.session is not None:  # the session says what it was made of
                rig.session.note(model_sha256=job.model.fingerprint())
            factory = rig_envs(rig, job.options)
        return factory(start_mode=start_mode, max_plays=max_plays)

    return make_env


def run(args: argparse.Namespace) -> int:
    import contextlib

    from chladni_models.core.errors import InputError

    if args.checkpoint_every < 0:
        raise InputError(None, f"--checkpoint-every must be 0 (none) or more, got {args.checkpoint_every}")
    job = _resumed(args) if args.resume is not None else _fresh(args)
    with contextlib.ExitStack() as stack:
        make_env = _rig_envs(args, job, stack)
        return _train(job, make_env, show_progress(args))


def _train(job: Any, make_env: Any, progress: bool) -> int:
    import sys

    from chladni_models.runs.training import run_summary, train_run

    try:
        result = train_run(job, make_env=make_env, progress=progress,
                           announce=lambda line: print(line, file=sys.stderr))
    except KeyboardInterrupt:
        if not job.stopped:
            raise
        kept = (f"the run up to episode {job.saved_episode}" if job.saved_episode
                else "the run's options (no checkpoint yet)")
        print(f"{job.out}: stopped; {job.partial} keeps {kept}: continue with chladni train --resume {job.out}",
              file=sys.stderr)
        raise
    print(run_summary(job, result))
    return 0
