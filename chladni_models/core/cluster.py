"""The Dask engine of sweeps and batches: a client of a scheduler or of a local cluster, one thread per worker,
and :func:`map_ordered` (one task per item, results in order, errors as one line).

Without a scheduler address a local cluster of worker processes is started (on 127.0.0.1), sized to the machine
unless told otherwise; with one, the work goes to that scheduler's workers (``dask scheduler`` / ``dask
worker``), which must see the same files at the same paths. Threads are set once, where the workers start: the
local cluster's workers start with one BLAS thread (the environment, read when numpy loads), and every worker,
however started, gets a plugin that pins torch and BLAS to one thread. Dask's own INFO logging is kept quiet
unless the process is verbose.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from chladni_models.core.errors import InputError

__all__ = ["THREAD_ENVIRONMENT", "dask_client", "map_ordered", "pin_threads", "restore_allocator"]

logger = logging.getLogger(__name__)

#: The environment of the local cluster's worker processes: one thread for every BLAS (read at numpy's import,
#: so it must be in place where the process starts; a worker plugin pins torch and BLAS again at run time).
THREAD_ENVIRONMENT = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def pin_threads() -> None:
    """One thread for torch and for every BLAS in this process (the learners' matrices are small: more threads
    only add hand-overs, and two sweep workers on two cores would fight over them)."""
    import torch

    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is a dependency
        return
    threadpool_limits(limits=1)


#: glibc's ``mallopt`` parameters (malloc.h) and the values a plain process's dynamic thresholds reach on a 64-bit
#: machine (DEFAULT_MMAP_THRESHOLD_MAX, and twice that for trimming).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD_BYTES = 32 * 2**20
# Seconds beyond the connect timeout that the scheduler's handshake may take.
_HANDSHAKE_S = 5.0


def restore_allocator() -> bool:
    """Give this process the memory allocator's behaviour of a plain Python process (glibc only).

    Dask's nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536`` (``distributed.nanny.pre-spawn-environ``:
    hand freed memory back to the OS at once). Setting it also freezes glibc's mmap threshold at 128 kB, so every
    array above that is mapped and unmapped anew: a learner that builds arrays of its transitions at every refit
    then spends much of its time in the kernel (the system and user times of a sweep's cell with and without this
    are in docs/sweeps.md, "The output folder", "Memory allocator"). Sets glibc's mmap and trim thresholds back
    to the values a plain process's dynamic thresholds reach; returns whether the thresholds were set.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, Windows, musl without mallopt): nothing to undo
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, 2 * _MMAP_THRESHOLD_BYTES))


def _plugin() -> Any:
    from distributed.diagnostics.plugin import WorkerPlugin

    class OneThread(WorkerPlugin):
        """Pins each worker to one torch and BLAS thread and restores the allocator's thresholds when it starts
        (and on every worker that joins)."""

        name = "chladni-one-thread"

        def setup(self, worker: Any) -> None:
            pin_threads()
            restore_allocator()

    return OneThread()


def _connect(client_class: Any, scheduler: str, timeout_s: float) -> Any:
    """A client of the scheduler at ``scheduler``, within ``timeout_s`` (plus a little for the handshake).

    Dask's own timeout covers the connection, not the handshake that follows: a server that accepts and never
    answers would hold the command for minutes, then end in a traceback. The client is made in a thread of its
    own (a daemon: one that never answers does not keep the process alive) and given up on at the deadline.
    """
    answer: queue.Queue[Any] = queue.Queue()

    def connect() -> None:
        try:
            answer.put(client_class(scheduler, timeout=timeout_s, set_as_default=False))
        except BaseException as exc:  # handed to the caller's thread
            answer.put(exc)

    threading.Thread(target=connect, name="chladni-connect", daemon=True).start()
    try:
        made = answer.get(timeout=timeout_s + _HANDSHAKE_S)
    except queue.Empty:
        raise InputError(None, f"--scheduler {scheduler}: accepted the connection but did not answer within "
                               f"{timeout_s + _HANDSHAKE_S:g} s (not a Dask scheduler?)") from None
    if isinstance(made, (OSError, TimeoutError, ValueError)):
        raise InputError(None, f"--scheduler {scheduler}: cannot connect ({' '.join(str(made).split())})")
    if isinstance(made, BaseException):
        raise made
    return made


def _client(scheduler: str | None, workers: int | None, timeout_s: float) -> tuple[Any, Any]:
    """A client of the scheduler at ``scheduler``, or of a new local cluster of ``workers`` processes."""
    from distributed import Client, LocalCluster

    # Dask logs every connection and worker at INFO on its own handlers: quiet unless this process is verbose.
    quiet = max(logging.WARNING, logging.getLogger().getEffectiveLevel())
    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker"):
        logging.getLogger(name).setLevel(quiet if name == "distributed" else max(quiet, logging.ERROR))
    if scheduler is not None:
        return _connect(Client, scheduler, timeout_s), None
    import dask

    n = workers or os.cpu_count() or 1
    # The nannies write their pre-spawn environment into this process's os.environ before they spawn a worker
    # (Dask's way of passing it on): without MALLOC_TRIM_THRESHOLD_ in it (None unsets it; see restore_allocator)
    # and with this process's environment put back once the workers run, so what this process starts later
    # (a fitting pool, a subprocess) gets the environment the user gave it.
    environment = dict(os.environ)
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
            # The scheduler's HTTP server (health, metrics) on a free loopback port: 8787 may be another cluster's.
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=":0", silence_logs=logging.ERROR, env=dict(THREAD_ENVIRONMENT))
    finally:
        if dict(os.environ) != environment:
            os.environ.clear()
            os.environ.update(environment)
    try:
        return Client(cluster, set_as_default=False), cluster
    except BaseException:
        cluster.close()
        raise


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None,
                connect_timeout_s: float = 20.0) -> Iterator[Any]:
    """A ``distributed.Client`` of the scheduler at ``scheduler`` or of a new local cluster of ``workers`` processes
    (default: the machine's cores), its workers pinned to one thread; closed (the local cluster with its workers)
    when the block ends.

    Raises
    ------
    InputError
        The scheduler cannot be reached within ``connect_timeout_s``.
    """
    client, cluster = _client(scheduler, workers, connect_timeout_s)
    try:
        client.register_plugin(_plugin(), name="chladni-one-thread")
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _guarded(function: Callable[[Any], Any], item: Any) -> tuple[str, Any]:
    """``function(item)`` on a worker, an :class:`InputError` returned as ``("error", (path, problem))``: bad input
    is an answer, not a failed task (a task that raises makes the worker log "Compute Failed" with its traceback
    on the user's stderr, beside the one line of the error)."""
    try:
        return "ok", function(item)
    except InputError as exc:
        return "error", (exc.path, exc.problem)


def map_ordered(client: Any, function: Callable[[Any], Any], items: Sequence[Any], *, progress: bool = False,
                desc: str = "work", unit: str = "item") -> list[Any]:
    """``[function(item) for item in items]``, one task per item on ``client``'s workers; the results in order.

    Raises
    ------
    InputError
        The first item (as they finish) whose task raised one: the others are cancelled.
    """
    from distributed import as_completed

    from chladni_models.core.progress import progress_bar

    futures = {client.submit(_guarded, function, item, pure=False): i for i, item in enumerate(items)}
    results: list[Any] = [None] * len(items)
    try:
        with progress_bar(total=len(items), desc=desc, unit=unit, disable=None if progress else True) as bar:
            for future in as_completed(futures, loop=client.loop):
                status, value = future.result()
                if status == "error":
                    raise InputError(*value)
                results[futures[future]] = value
                bar.update()
    finally:
        client.cancel(list(futures))
    return results
