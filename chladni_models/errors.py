"""Errors that the command line reports as one line and exit code 2."""

from __future__ import annotations

from os import PathLike

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input that cannot be processed: the message names the file and the problem.

    The CLI prints ``str(error)`` as a single line on stderr and exits with code 2.

    Parameters
    ----------
    path : path-like or None
        The offending file (or ``None`` when the problem is not tied to a file, e.g. a bad option).
    problem : str
        What is wrong, in one short sentence without a trailing full stop.
    """

    def __init__(self, path: str | PathLike[str] | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = " ".join(str(problem).split())  # guarantee a single line
        super().__init__(self.problem if self.path is None else f"{self.path}: {self.problem}")

    def __reduce__(self) -> tuple[type[InputError], tuple[str | None, str]]:
        # Rebuilt from its two arguments (the default would pass only the message): an error raised in a worker
        # process (a Dask worker, a process pool) reaches the command line intact.
        return type(self), (self.path, self.problem)
