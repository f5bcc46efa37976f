"""A model-based optimizer's tell and fit, in a worker process of its own (issue 27).

A Gaussian process's fit is 0.05-1 s of NumPy, SciPy and scikit-learn, most
of it Python that holds the interpreter lock.  In the server's process it
took CPU time and the lock from the robots' requests: beside a gp-bo run
fitting after every result, the other run's lease p99 was 200 ms on the
2-core lab machine (docs/benchmarks.md).  The conductor's rehearsal of an
optimizer that declares ``slow_tell`` therefore sends it here: the worker
tells it the batches, prepares its next ask (``Optimizer.prepare``), and
sends it back.  It is the same object either way (pickled between our own
processes in memory, never stored), so nothing a run asks changes.

One worker per server process, started on first use and kept: it imports
scikit-learn once.  If it dies, the rehearsal runs in this process, as
before, and a new worker is started for the next one.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Sequence

from evolution.optimizer import Evaluation, Optimizer

log = logging.getLogger("evohil.optimizer_worker")

_pool: ProcessPoolExecutor | None = None
_pool_guard = threading.Lock()


def tell_and_prepare(optimizer: Optimizer, tells: Sequence[Sequence[Evaluation]]) -> Optimizer:
    """``optimizer`` told each of ``tells`` in order and prepared: done in the worker, or here if it cannot be."""
    try:
        return _worker().submit(_tell_and_prepare, optimizer, list(tells)).result()
    except BrokenProcessPool:
        log.warning("the optimizer worker died; telling in the server process, and starting a new worker next time")
        _discard_worker()
    return _tell_and_prepare(optimizer, tells)


def _tell_and_prepare(optimizer: Optimizer, tells: Sequence[Sequence[Evaluation]]) -> Optimizer:
    for evaluations in tells:
        optimizer.tell(evaluations)
    optimizer.prepare()
    return optimizer


def _worker() -> ProcessPoolExecutor:
    global _pool
    with _pool_guard:
        if _pool is None:
            # spawn, not fork: the server has threads (the conductor, the reaper, the event loop)
            _pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        return _pool


def _discard_worker() -> None:
    global _pool
    with _pool_guard:
        if _pool is not None:
            _pool.shutdown(wait=False, cancel_futures=True)
        _pool = None


def shutdown() -> None:
    """Stop the worker (the server's shutdown)."""
    _discard_worker()
