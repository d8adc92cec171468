"""The ``chladni`` command line: one sub-command per pipeline stage (see ``pipelines/``)."""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType

from . import __version__
from .errors import InputError

__all__ = ["build_parser", "main"]


def _stage_modules() -> list[ModuleType]:
    """Every ``pipelines`` module that declares a ``COMMAND``, in their declared ``ORDER``."""
    import pipelines

    found = []
    for info in pkgutil.iter_modules(pipelines.__path__):
        module = importlib.import_module(f"pipelines.{info.name}")
        if hasattr(module, "COMMAND"):
            found.append(module)
    return sorted(found, key=lambda m: (getattr(m, "ORDER", 100), m.COMMAND))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every stage's sub-command."""
    parser = argparse.ArgumentParser(
        prog="chladni",
        description="Plate models for acoustic manipulation on Chladni plates: import, synthesise, track, "
                    "fit, simulate, learn and report.",
        epilog="Run 'chladni COMMAND --help' for a command's options. Bad input exits with code 2.")
    parser.add_argument("--version", action="version", version=f"chladni-models {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in _stage_modules():
        doc = (module.__doc__ or "").strip().splitlines()
        help_line = doc[0] if doc else module.COMMAND
        p = sub.add_parser(module.COMMAND, help=help_line, description=(module.__doc__ or "").strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 success, 2 bad input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.ERROR if args.quiet else {0: logging.WARNING, 1: logging.INFO}.get(args.verbose, logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.verbose == 0:
        # Third-party chatter (trackpy prints a line per frame at INFO) drowns our own summaries.
        for noisy in ("trackpy", "matplotlib", "numba", "PIL"):
            logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"chladni {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # Output piped into `head` and the like: not an error of ours.
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"chladni {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
