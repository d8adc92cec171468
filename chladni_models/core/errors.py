"""Errors that the command line reports as one line and exit code 2."""

from __future__ import annotations

from os import PathLike

__all__ = ["InputError", "InvalidParameterError", "OptionInputError"]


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


class OptionInputError(InputError):
    """An :class:`InputError` that the value of a library parameter causes (``parameter``: ``"Class.name"``, e.g.
    ``"DPController.grid"``): the command line names the option that set it."""

    def __init__(self, parameter: str, problem: str) -> None:
        self.parameter = str(parameter)
        super().__init__(None, problem)

    def __reduce__(self) -> tuple[type[OptionInputError], tuple[str, str]]:  # type: ignore[override]
        return type(self), (self.parameter, self.problem)


class InvalidParameterError(ValueError):
    """A parameter of the library outside its range or of the wrong type: a :class:`~.fitting.PlateFitter`
    parameter, a field of a learner's configuration (:class:`~.learning.CheckedConfig`), or a setting too large
    for the task.

    ``str(error)`` is ``"{parameter} {problem}"``; the command line reports it under its option's name.
    """

    def __init__(self, parameter: str, problem: str) -> None:
        self.parameter = parameter
        self.problem = problem
        super().__init__(f"{parameter} {problem}")

    def __reduce__(self) -> tuple[type[InvalidParameterError], tuple[str, str]]:
        return type(self), (self.parameter, self.problem)   # as InputError's: intact across processes
