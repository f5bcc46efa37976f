"""A model-based optimizer's tell and fit, in a worker process of its own (issue 27).

A Gaussian process's fit and the choice of its next candidate are 0.05-1 s
of NumPy, SciPy and scikit-learn after each result.  In the server's
process they competed with the robots' requests for CPU and for the
interpreter lock.  The conductor's rehearsal of an optimizer that declares
``slow_tell`` therefore sends it here: the worker tells it the batches,
prepares its next ask (``Optimizer.prepare``: a point for each of the run's
robots), and sends it back.  It is the same object either way (pickled
between our own processes in memory, never stored), so nothing a run asks
changes.  Beside a gp-bo run on the 2-core lab machine, the other run's
lease median went from 20 to 13 ms with the worker, and its p99 from 200
to 169 ms; with every point prepared here, to 47-83 ms (docs/benchmarks.md).

One worker per server process, started on first use and kept: it imports
scikit-learn once.  It runs at a lower priority (nice 10): the robots'
requests come first.  If it dies, the rehearsal runs in this process, as
before, and a new worker is started for the next one; a process that cannot
start one (a daemonic multiprocessing worker) tells in itself.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Sequence

from evolution.optimizer import Evaluation, Optimizer

log = logging.getLogger("evohil.optimizer_worker")

_pool: ProcessPoolExecutor | None = None
_unavailable = False  # this process cannot start one (a daemonic multiprocessing worker, as the benchmarks' pools)
# The worker's niceness: on a 2-core lab PC its fits would otherwise take CPU from the robots' requests
# (the other run's lease p99 was 221 ms beside a gp-bo run at nice 0, docs/benchmarks.md).
WORKER_NICENESS = 10
PARENT_CHECK_SECONDS = 1.0  # how soon a worker whose server was killed ends
_pool_guard = threading.Lock()


def tell_and_prepare(optimizer: Optimizer, tells: Sequence[Sequence[Evaluation]], ahead: int = 1) -> Optimizer:
    """A copy of ``optimizer`` told each of ``tells`` in order and prepared for an ask of ``ahead``: in the worker, or here if it cannot be.

    ``optimizer`` itself is left as it was, either way.  What the optimizer
    raises comes back from the worker and is raised here, as if it had run here.
    """
    global _unavailable
    if not _unavailable:
        try:
            future = _worker().submit(_tell_and_prepare, optimizer, list(tells), ahead)
        except Exception as exc:  # noqa: BLE001 - no worker in this process (a daemonic one may not have children): tell here
            log.warning("no optimizer worker process (%s: %s); model fits run in this process", type(exc).__name__, exc)
            _unavailable = True
            _discard_worker()
        else:
            try:
                return future.result()
            except BrokenProcessPool:
                log.warning("the optimizer worker died; telling in this process, and starting a new worker next time")
                _discard_worker()
    return _tell_and_prepare(copy.deepcopy(optimizer), tells, ahead)  # a copy, as the worker's pickling makes one


def _tell_and_prepare(optimizer: Optimizer, tells: Sequence[Sequence[Evaluation]], ahead: int) -> Optimizer:
    for evaluations in tells:
        optimizer.tell(evaluations)
    optimizer.prepare(ahead)
    return optimizer


def _worker() -> ProcessPoolExecutor:
    global _pool
    with _pool_guard:
        if _pool is None:
            # spawn, not fork: the server has threads (the conductor, the reaper, the event loop)
            _pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_start_worker, initargs=(os.getpid(),))
        return _pool


def _start_worker(server_pid: int) -> None:
    """In the worker: a lower priority, and an end of its own when the server is gone.

    A server killed with SIGKILL cannot stop its worker, and the worker,
    blocked on its call queue, would wait for work forever (found after the
    kill tests: workers orphaned for good, 130 MB each).
    """
    with contextlib.suppress(OSError, AttributeError):  # AttributeError: no os.nice (Windows)
        os.nice(WORKER_NICENESS)
    threading.Thread(target=_exit_with_the_server, args=(server_pid,), name="server-watch", daemon=True).start()


def _exit_with_the_server(server_pid: int) -> None:
    while os.getppid() == server_pid:
        time.sleep(PARENT_CHECK_SECONDS)
    os._exit(0)


def _discard_worker() -> None:
    global _pool
    with _pool_guard:
        if _pool is not None:
            _pool.shutdown(wait=False, cancel_futures=True)
        _pool = None


def shutdown() -> None:
    """Stop the worker (the server's shutdown)."""
    _discard_worker()
