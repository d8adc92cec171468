"""Worker processes that die with their parent: the one way the package starts a process pool.

A pool from :func:`process_pool` is a :class:`multiprocessing.pool.Pool` whose workers

- are terminated when the ``with`` block ends, normally or by an exception (an interrupt, ``SIGTERM`` turned
  into :class:`KeyboardInterrupt` by the command line): no worker computes on after its parent gave up;
- ask the kernel to be sent ``SIGTERM`` when their parent process dies (Linux ``PR_SET_PDEATHSIG``), so even a
  parent killed with ``SIGKILL`` leaves no orphan holding the terminal's pipes;
- ignore ``SIGINT``: Ctrl-C reaches the whole process group, and the parent alone decides (one "interrupted"
  line instead of a traceback per worker).

This module imports nothing of the package.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Sequence
from multiprocessing.pool import Pool

__all__ = ["process_pool"]

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """Ask the kernel for ``SIGTERM`` when the parent dies (Linux only; elsewhere the pool's terminate serves)."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - no prctl: keep the pool's own terminate
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def _initialise(user_initializer: Callable[[], None] | None) -> None:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if user_initializer is not None:
        user_initializer()


def process_pool(processes: int, method: str, *, initializer: Callable[[], None] | None = None,
                 preload: Sequence[str] = ()) -> Pool:
    """A pool of ``processes`` workers started with ``method`` (``"fork"``, ``"spawn"`` or ``"forkserver"``).

    Use it as a context manager (``with process_pool(2, "spawn") as pool: pool.imap(...)``): the workers are
    terminated when the block ends.

    Parameters
    ----------
    processes : int
        Number of workers (at least 1).
    method : str
        The multiprocessing start method.
    initializer : callable, optional
        Run in each worker after the signal set-up (a module-level function, so that it pickles).
    preload : sequence of str
        Modules the fork server imports once (``method="forkserver"`` only).
    """
    if processes < 1:
        raise ValueError(f"processes must be at least 1, got {processes}")
    ctx = multiprocessing.get_context(method)
    if preload and method == "forkserver":
        ctx.set_forkserver_preload(list(preload))
    return ctx.Pool(processes=processes, initializer=_initialise, initargs=(initializer,))
