"""The ``chladni`` command line: one sub-command per pipeline stage, from an explicit ordered command table.

:data:`COMMANDS` lists every sub-command in the order ``chladni --help`` shows them (the order of the
pipeline), each with the stage module that implements it and its one-line summary. Only the module of the
command being run is imported, so ``chladni --help`` and a typo stay fast (torch, OpenCV and trackpy are
imported by the stages that need them).

A stage module has a docstring (the command's description), ``add_arguments(parser)`` and ``run(args) -> int``;
it parses, calls the library, prints, and imports no other stage module (shared argument types live in
:mod:`pipelines._common`). Errors: :class:`chladni_models.InputError` (bad input) is printed as one line and
exits with code 2; an interrupt exits with code 130.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import logging
import signal
import sys
from collections.abc import Sequence
from typing import NamedTuple

from chladni_models._version import code_line
from chladni_models.core.errors import InputError

__all__ = ["COMMANDS", "Command", "build_parser", "main"]


class Command(NamedTuple):
    """One sub-command: its name, the stage module implementing it, and the line ``chladni --help`` shows."""

    name: str
    module: str
    summary: str


#: Every sub-command, in pipeline order.
COMMANDS: tuple[Command, ...] = (
    Command("synth-plate", "pipelines.synth_plate", "write a physical reference plate (ground truth) as a plate model"),
    Command("import-mat", "pipelines.import_mat", "import the lab's MATLAB plate maps as a plate model"),
    Command("info", "pipelines.info", "summarise a plate model; optionally plot every field"),
    Command("compare", "pipelines.compare", "compare a plate model with a reference: per-note and overall errors"),
    Command("synth-recording", "pipelines.synth_recording",
            "write a synthetic camera recording of a truth plate, with the true ball positions"),
    Command("track", "pipelines.track", "track the balls of a recording: detection, linking, pixels to plate mm"),
    Command("samples", "pipelines.samples", "turn tracks into per-play displacement samples"),
    Command("fit", "pipelines.fit", "fit a plate model from displacement samples (robust 2-D LOESS per note)"),
    Command("fit-video", "pipelines.fit_video", "from a recording straight to a plate model: track, samples, fit"),
    Command("simulate", "pipelines.simulate", "run a reference controller (random, greedy or dp) on a simulated plate"),
    Command("train", "pipelines.train", "learn a note-playing policy from interaction with a simulated plate"),
    Command("evaluate", "pipelines.evaluate", "evaluate a trained policy beside the reference controllers"),
    Command("report", "pipelines.report", "write the HTML report of a training run, its figures and metrics"),
    Command("export", "pipelines.export", "export a plate model as the lab's MATLAB maps, or results as CSV"),
    Command("assemble", "pipelines.assemble", "assemble many particles into a shape on a simulated plate (or a rig)"),
    Command("rig", "pipelines.rig", "check a rig (camera, plate outline, signal output): frames, detections, latency"),
    Command("control", "pipelines.control", "closed-loop control of particles on a rig with a policy or a controller"),
    Command("sweep", "pipelines.sweep", "run a sweep of training cells (plates x tasks x algorithms x seeds) on Dask"),
)

_BY_NAME = {c.name: c for c in COMMANDS}


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, with a suggestion for a mistyped option, and exit code 2."""

    #: The words being parsed (set by :func:`main`), to find a mistyped option behind any error.
    words: tuple[str, ...] = ()

    def _suggestion(self) -> str:
        known = [s for s in self._option_string_actions if s.startswith("--")]
        for word in self.words:
            name = word.split("=")[0]
            if name.startswith("--") and name not in known:
                close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
                if close:
                    return f" (unknown option {name}: did you mean {close[0]}?)"
        return ""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}{self._suggestion()} (see '{self.prog} --help')\n")


def _add_output_options(parser: argparse.ArgumentParser, *, default: object) -> None:
    parser.add_argument("-v", "--verbose", action="count", default=default, help="more log output (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", default=default, help="only errors")


def _global_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="chladni",
        description="Plate models for acoustic manipulation on Chladni plates: import, synthesise, track, "
                    "fit, simulate, learn and report.",
        epilog="Run 'chladni COMMAND --help' for a command's options. Bad input exits with code 2. Each command "
               "calls the library's stage package (chladni_models.plates, .recordings, .tracking, .fitting, "
               ".simulation, .learning, .runs, .report, .rig, .assembly, .sweep; chladni_models.api lists the "
               "public names).")
    parser.add_argument("--version", action="version", version=f"chladni-models {code_line()}")
    _add_output_options(parser, default=None)
    return parser


def _chosen(argv: Sequence[str]) -> str | None:
    """The sub-command named in ``argv`` (the first word that is not an option), if it is one of ours."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in _BY_NAME else None
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser: every sub-command listed, with the options of ``command`` (only its module imported);
    ``None`` gives every command its options (imports them all: for tests and documentation tools)."""
    parser = _global_parser()
    parser.commands = {}  # type: ignore[attr-defined]
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    for entry in COMMANDS:
        if command is not None and entry.name != command:
            sub.add_parser(entry.name, help=entry.summary, add_help=False)
            continue
        module = importlib.import_module(entry.module)
        p = sub.add_parser(entry.name, help=entry.summary, description=(module.__doc__ or "").strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        # -q and -v work after the command too; SUPPRESS keeps a global one given before it.
        _add_output_options(p, default=argparse.SUPPRESS)
        p.set_defaults(_run=module.run)
        parser.commands[entry.name] = p  # type: ignore[attr-defined]
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like an interrupt (outputs are built aside, so nothing half-written is left)."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Terminated


#: The option that sets a library parameter, by the parameter an OptionInputError names.
_OPTION_OF = {"DPController.grid": "dp_grid"}


def _named(error: Exception, args: argparse.Namespace) -> str:
    """The message of ``error``, led by the option that set the parameter it is about (``--dp-grid 3: ...``)."""
    dest = _OPTION_OF.get(getattr(error, "parameter", ""))
    if dest is None or getattr(args, dest, None) is None:
        return str(error)
    return f"--{dest.replace('_', '-')} {getattr(args, dest)}: {error}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 success, 2 bad input or an output that cannot be written, 130
    interrupted by Ctrl-C, 143 terminated by SIGTERM)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # From the first moment: a SIGTERM while the stage's modules load ends with the same one line.
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _main(argv)
    except KeyboardInterrupt as exc:  # before a command was chosen (while parsing or importing)
        return _interrupted("chladni", exc)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupted(prog: str, exc: KeyboardInterrupt) -> int:
    """Say how the run was stopped, in one line; the exit code of Ctrl-C (130) or SIGTERM (143)."""
    terminated = isinstance(exc, _Terminated)
    print(f"{prog}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
    return 143 if terminated else 130


def _main(argv: list[str]) -> int:
    chosen = _chosen(argv)
    # Without a known command argparse only prints help or an error: no stage module is imported ("" names none).
    parser = build_parser(chosen or "")
    _Parser.words = tuple(argv)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # reported by the command's own parser, which knows the options to suggest
        parser.commands.get(args.command, parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    verbose, quiet = args.verbose or 0, bool(args.quiet)
    level = logging.ERROR if quiet else {0: logging.WARNING, 1: logging.INFO}.get(verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if verbose == 0:
        # Third-party chatter (trackpy prints a line per frame at INFO) drowns our own summaries.
        for noisy in ("trackpy", "matplotlib", "numba", "PIL"):
            logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"chladni {args.command}: error: {_named(exc, args)}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # Output piped into `head` and the like: not an error of ours.
        sys.stderr.close()
        return 0
    except KeyboardInterrupt as exc:
        return _interrupted(f"chladni {args.command}", exc)
    except OSError as exc:
        # The last resort for a fault the stage did not name (writes go through fileio, which names the file).
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"chladni {args.command}: error: {where}{' '.join(str(exc.strerror or exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
