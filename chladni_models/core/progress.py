"""Progress of long work: a bar on a terminal, a line every :data:`LOG_INTERVAL_S` seconds in a log.

:func:`progress_bar` takes tqdm's arguments. On a terminal it is tqdm's bar on stderr. With stderr piped or
redirected (``tee``, ``nohup``, CI) a bar would be invisible (tqdm's default) or a stream of carriage returns;
there it writes a whole line, at most one per :data:`LOG_INTERVAL_S` seconds and none for work that ends sooner,
so a log shows how far a long stage has come without burying its result.
"""

from __future__ import annotations

import sys
import time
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
    is not one, a line every :data:`LOG_INTERVAL_S` seconds (the first after as long, the last at the end of work
    that showed any)."""
    from tqdm import tqdm

    if disable is True:
        return tqdm(*args, disable=True, **kwargs)
    stream = kwargs.pop("file", None) or sys.stderr
    if getattr(stream, "isatty", lambda: False)():
        return tqdm(*args, file=stream, **kwargs)

    class LogBar(tqdm):
        """tqdm that displays at most once a :data:`LOG_INTERVAL_S` (a status that names its step refreshes
        the bar at every step), and at its close only if it displayed before."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            self._made = time.monotonic()
            super().__init__(*args, **kwargs)

        def display(self, msg: str | None = None, pos: int | None = None) -> bool:
            now = time.monotonic()
            closing = getattr(self, "_closing", False)
            if closing and not getattr(self, "_shown", False):
                return True
            if not closing and now - getattr(self, "_last_shown", self._made) < LOG_INTERVAL_S:
                return True
            self._shown, self._last_shown = True, now
            return super().display(msg, pos)

        def close(self) -> None:
            self._closing = True
            super().close()

    kwargs.update(mininterval=min(LOG_INTERVAL_S, 1.0), ncols=100, ascii=True, leave=True)
    return LogBar(*args, file=_Lines(stream), **kwargs)
