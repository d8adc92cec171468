"""Progress of long work: a bar on a terminal, a line every :data:`LOG_INTERVAL_S` seconds in a log.

:func:`progress_bar` takes tqdm's arguments. On a terminal it is tqdm's bar on stderr. With stderr piped or
redirected (``tee``, ``nohup``, CI) a bar would be invisible (tqdm's default) or a stream of carriage returns;
there it writes a whole line, at most one per :data:`LOG_INTERVAL_S` seconds and none for work that ends sooner,
so a log shows how far a long stage has come without burying its result.
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["LOG_INTERVAL_S", "progress_bar"]

#: Seconds between two progress lines when stderr is not a terminal (and before the first one).
LOG_INTERVAL_S = 15.0


class _Lines:
    """A stream for tqdm that writes each refresh of the bar as one line of ``stream`` (tqdm redraws in place
    with carriage returns; a log wants lines)."""

    def __init__(self, stream: Any) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line:  # tqdm clears a closed bar with spaces: nothing to log
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(*args: Any, disable: bool | None = None, **kwargs: Any) -> Any:
    """A tqdm progress bar on stderr: ``disable=True`` shows nothing, otherwise a bar on a terminal and, when stderr
    is not one, a line every :data:`LOG_INTERVAL_S` seconds (the first after as long)."""
    from tqdm import tqdm

    if disable is True:
        return tqdm(*args, disable=True, **kwargs)
    stream = kwargs.pop("file", None) or sys.stderr
    if getattr(stream, "isatty", lambda: False)():
        return tqdm(*args, file=stream, **kwargs)
    kwargs.update(mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S, delay=LOG_INTERVAL_S, ncols=100,
                  ascii=True, leave=True)
    return tqdm(*args, file=_Lines(stream), **kwargs)
