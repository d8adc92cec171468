"""The package version and the code's identity, in a module of its own so that the lowest floors (file IO's
provenance) can read them without importing the package (whose ``__init__`` registers the environment and imports
the simulator)."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

__version__ = "0.1.0"


@functools.cache
def code_identity() -> dict[str, object]:
    """Which program this is: ``version``, and where the package runs from a git checkout (an editable install,
    as ``make`` sets up) its ``commit`` (the hash of HEAD) and ``dirty`` (whether tracked files differ from it);
    both None elsewhere (a wheel). Asked of git once per process."""
    root = Path(__file__).resolve().parent.parent
    identity: dict[str, object] = {"version": __version__, "commit": None, "dirty": None}
    if not (root / ".git").exists():
        return identity
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):  # no git on the machine, or not a repository after all
        return identity
    identity.update(commit=commit or None, dirty=bool(status.strip()))
    return identity


def code_line() -> str:
    """The identity in a line: ``0.1.0 (commit 1a2b3c4d5e6f, with uncommitted changes)``, or the version alone."""
    identity = code_identity()
    if not identity["commit"]:
        return __version__
    dirty = ", with uncommitted changes" if identity["dirty"] else ""
    return f"{__version__} (commit {str(identity['commit'])[:12]}{dirty})"
