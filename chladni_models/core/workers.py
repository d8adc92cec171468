"""Worker processes that die with their parent: the one way the package starts a process pool.

A pool from :func:`process_pool` is a :class:`multiprocessing.pool.Pool` whose workers

- are terminated when the ``with`` block ends, normally or by an exception (an interrupt, ``SIGTERM`` turned
  into :class:`KeyboardInterrupt` by the command line): no worker computes on after its parent gave up;
- ask the kernel to be sent ``SIGTERM`` when their parent process dies (Linux ``PR_SET_PDEATHSIG``), so even a
  parent killed with ``SIGKILL`` leaves no orphan holding the terminal's pipes; a fork server's worker (whose
  parent is the fork server, which lives on as long as any of its workers does) watches the process that
  asked for the pool instead, and a worker that was still starting when that one died ends as it finds out;
  a worker whose result has nowhere to go (``SIGPIPE``) ends quietly too;
- ignore ``SIGINT``: Ctrl-C reaches the whole process group, and the parent alone decides (one "interrupted"
  line instead of a traceback per worker);
- are started with ``SIGINT`` and ``SIGTERM`` held back (:func:`~chladni_models.core.fileio.interrupts_deferred`):
  an interrupt while the pool starts is handled once every worker exists (the pool is then terminated), not
  half-way, when a worker that is still starting finds the parent's queues gone and prints a traceback; a
  worker releases the signals once it ignores ``SIGINT``.

This module imports only :mod:`chladni_models.core.fileio` of the package.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from multiprocessing.pool import Pool

from chladni_models.core.fileio import interrupts_deferred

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
    # The request covers only a parent alive now. A parent that died before (the process that asked for the
    # pool, when this worker's own parent is the fork server) is caught by its pid: parent_process().is_alive()
    # cannot tell, as its sentinel is the start-up pipe, at its end once the worker has read it.
    owner = multiprocessing.parent_process()
    if os.getppid() != parent or (owner is not None and not _alive(owner.pid)):
        os._exit(1)
    if owner is not None and owner.pid is not None and owner.pid != parent:
        # A fork server's worker: the kernel would signal it when the fork server dies, but the fork server
        # lives as long as any of its workers holds its "alive" pipe, and an idle worker waits for tasks forever.
        threading.Thread(target=_exit_with, args=(owner.pid,), name="exit-with-owner", daemon=True).start()


def _exit_with(pid: int) -> None:
    """End this process once process ``pid`` has ended (a pidfd where there is one, else a poll every 0.2 s)."""
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        fd = None
    if fd is not None:
        select.select([fd], [], [])  # readable once the process has ended
    else:  # pragma: no cover - kernels before 5.3
        while _alive(pid):
            time.sleep(0.2)
    os._exit(1)


def _alive(pid: int | None) -> bool:
    if pid is None:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _initialise(user_initializer: Callable[[], None] | None) -> None:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "SIGPIPE"):
        # A worker's pipes lead to its parent: once that is gone, a result cannot be delivered, and the worker
        # should end quietly, not print a BrokenPipeError traceback before the death signal arrives.
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):
        # Held back by the parent while the pool started (inherited): a SIGTERM that came meanwhile ends us now.
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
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
    pool: Pool | None = None
    try:
        with interrupts_deferred():
            pool = ctx.Pool(processes=processes, initializer=_initialise, initargs=(initializer,))
        # A held signal is handled as the block ends, here: the workers must not outlive it.
    except BaseException:
        if pool is not None:
            pool.terminate()
        raise
    return pool
