"""The conductor: advances runs beside the robots' requests (issue 25).

A robot's lease, heartbeat, result or failure only records what the robot
said and, where the run has something to do now, marks it due
(``runs.mark_due``: ``runs.due_at``).  The conductor takes a due run and, in
one write transaction, applies the results' per-trial rules (twins,
calibration), tells the optimizer every settled batch, asks for the next,
stores and queues it, and clears the mark.  So:

* a robot never waits for the optimizer: its request commits in a few
  statements, whatever the population or the optimizer;
* each conducting is one transaction, idempotent and restartable: a SIGKILL
  anywhere in it loses nothing (the mark is cleared in the same commit as the
  work), and the next conductor, in this process after a restart or on
  another server, does exactly the same work from the same rows;
* a slow ``tell`` (a model-based optimizer) is rehearsed on a read snapshot
  first (``runs.rehearse_tell``), so it holds no write lock: on SQLite every
  robot of every run would wait behind it.

Who conducts, and when: after a request whose transaction marked runs due,
its response is sent first, and then the same worker conducts them
(``ConductAfterResponse``); the ``Conductor`` thread conducts whatever else
is due (marks made by the lease reaper, by another server, or left by a
crash) at start and every ``interval_seconds``.  Only one conductor works on
a run at a time: in this process a lock per run; across the servers of a
fleet on PostgreSQL a session-level advisory lock per run
(``pg_try_advisory_lock``), which the database releases by itself if the
server dies holding it.  A server that finds a run claimed elsewhere leaves
it: the claimant looks again once it is done, and sees the newer mark.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextvars import ContextVar

import anyio
from sqlalchemy import select, text

from evolution.registry import optimizer_class
from server.service import batches, run_rows, telling
from server.store.db import Database
from server.store.models import Run

log = logging.getLogger("evohil.conductor")

# "evo" 2: the class of the per-run advisory locks (the lease reaper's is "evo" 1).
CONDUCTOR_LOCK_CLASS = 0x65766F02
# A run marked due again while it was being conducted is conducted again at once, this many times at most in a row.
MAX_ROUNDS_IN_A_ROW = 50
# Rehearsals of a run's tell before the conductor tells under the write lock (results kept landing in between).
REHEARSALS = 3
# A tell slower than this is never repeated under the write lock, and is rehearsed on a copy of the optimizer
# (rebuilding it would replay slow tells).  A GA's or a steady-state FSM search's tell takes a few ms.
SLOW_TELL_SECONDS = 0.05
# After storing a chunk of a big batch on SQLite, the conductor waits this many times as long as it took (batches.store_next_chunk).
PAUSE_BETWEEN_CHUNKS = 1.0
# The last rehearsed tell's seconds, by run (this process's; a new process learns it at the run's first tell).
_tell_seconds: dict[int, float] = {}

# The runs that the transactions of the request being served marked due; None outside a request.
_DUE_IN_THIS_REQUEST: ContextVar[set[int] | None] = ContextVar("evohil_due_in_this_request", default=None)


def due_run_ids(db: Database) -> list[int]:
    """Every run with work for the conductor, the longest waiting first."""
    with db.read() as session:
        return list(session.scalars(select(Run.id).where(Run.due_at.is_not(None)).order_by(Run.due_at, Run.id)))


def _due_and_storing(db: Database, run_id: int) -> tuple[bool, bool]:
    """Whether the run is due, and whether a big batch of it is being stored (one read for both)."""
    with db.read() as session:
        row = session.execute(select(Run.due_at, Run.storing_ask_first).where(Run.id == run_id)).first()
        return (False, False) if row is None else (row.due_at is not None, row.storing_ask_first is not None)


def is_due(db: Database, run_id: int) -> bool:
    with db.read() as session:
        return session.scalar(select(Run.due_at).where(Run.id == run_id)) is not None


def conduct_run(db: Database, run_id: int) -> bool:
    """Advance one run if it is due: rehearse the tell on a snapshot, then do the work in one write transaction.

    True if it did the work, False if the run was not (or no longer) due.
    If results landed between the rehearsal and the write transaction, the
    transaction tells them itself when the rehearsal's tell was quick; when
    it was slow (over SLOW_TELL_SECONDS, or the optimizer declares
    ``slow_tell``), it tells what was rehearsed and leaves the rest due for
    the next round, and when there was nothing to rehearse it rolls back and
    the rehearsal starts again, so that no slow tell runs under the write
    lock.  After REHEARSALS tries it tells there anyway, so
    that a run whose results never stop landing still moves.  The caller
    holds the run's claim (``Conductor``), or is the only writer
    (``conduct_due_runs``).
    """
    for attempt in range(REHEARSALS + 1):
        with db.read() as session:
            run = session.get(Run, run_id)
            if run is None or run.due_at is None:
                return False
            declared_slow = optimizer_class(run.optimizer).slow_tell  # a model-based optimizer: slow even when this tell was not
            slow = declared_slow or _tell_seconds.get(run_id, 0.0) > SLOW_TELL_SECONDS
            plan = telling.rehearse_tell(session, run, db.optimizer_cache, keep_original=slow)
        if plan is not None and plan.failure is None:
            _tell_seconds[run_id] = plan.tell_seconds
        strict = attempt < REHEARSALS and (plan is None or declared_slow or plan.tell_seconds > SLOW_TELL_SECONDS)
        try:
            with db.write() as session:
                run = run_rows.get_run(session, run_id, for_update=True)
                if run.due_at is None:  # conducted meanwhile (by a conductor that did not need the claim: a tool)
                    return False
                run.due_at = None
                telling.apply_landed_results(session, run)
                if run.storing_ask_first is not None:  # nothing is told until the batch asked last is stored whole
                    batches.store_next_chunk(session, run)
                else:
                    telling.advance_step(session, run, plan, strict)
            return True
        except telling.TellNotRehearsed:
            log.debug("run %d: results landed after the rehearsal; rehearsing again", run_id)
    raise AssertionError("unreachable: the last attempt is not strict")


def conduct_due_runs(db: Database) -> int:
    """Conduct every due run until none is, in this thread (a process with one writer: the benchmarks' local robots); how many were conducted."""
    conducted = 0
    while ids := due_run_ids(db):
        for run_id in ids:
            conducted += conduct_run(db, run_id)
    return conducted


class Conductor:
    """Conducts due runs: right after the requests that marked them, and in a thread for the rest."""

    def __init__(self, db: Database, interval_seconds: float = 1.0, on_conducted: Callable[[float], None] | None = None) -> None:
        """``on_conducted``: called with each conducting's seconds (the server's metrics)."""
        self._db, self._interval, self._on_conducted = db, interval_seconds, on_conducted
        self._run_locks: dict[int, threading.Lock] = {}
        self._claim_waited: set[int] = set()  # the runs whose claim a thread is blocked on (one at most per run: _claim)
        self._run_locks_guard = threading.Lock()
        self._wake, self._stop = threading.Event(), threading.Event()
        self._conducted = threading.Condition()  # notified after each conducting's commit (wait_for_conducting)
        self._thread = threading.Thread(target=self._loop, name="conductor", daemon=True)
        db.commit_hooks.append(self._after_commit)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=30)

    def _after_commit(self, session) -> None:
        due = session.info.pop(run_rows.DUE_RUN_IDS, None)
        if not due:
            return
        in_request = _DUE_IN_THIS_REQUEST.get()
        if in_request is not None:
            in_request.update(due)  # conducted once its response is sent
        else:
            self._wake.set()  # the reaper, a tool: the thread takes them

    def conduct(self, run_ids: Iterable[int], wait: bool = True) -> None:
        """Conduct these runs until none of them is due.

        ``wait``: for a claim another thread of this process holds, unless a
        thread already waits for it (which then conducts the run); else skip
        the run.  So with requests at once a run may still be due on return:
        its conducting is another thread's.
        """
        for run_id in sorted(set(run_ids)):
            try:
                self._conduct_until_quiet(run_id, wait)
            except Exception:  # left due: the thread tries again at its next pass
                log.exception("conducting run %d failed; it stays due", run_id)

    def conduct_due(self, wait: bool = True) -> None:
        self.conduct(due_run_ids(self._db), wait=wait)

    def _conduct_until_quiet(self, run_id: int, wait: bool) -> None:
        for _round in range(MAX_ROUNDS_IN_A_ROW):
            took = None
            with self._claim(run_id, wait) as claimed:
                if not claimed:
                    return  # another conductor has it, and looks again when it is done
                started = time.perf_counter()
                if conduct_run(self._db, run_id):
                    took = time.perf_counter() - started
                    if self._on_conducted is not None:
                        self._on_conducted(took)
                    with self._conducted:
                        self._conducted.notify_all()
            due, storing = _due_and_storing(self._db, run_id)
            if took is not None and storing and self._db.is_sqlite:
                # Between two chunks of a big batch the robots' requests go first: a waiting
                # writer would otherwise find SQLite's write lock taken again at once.  (On
                # PostgreSQL a lease locks only its own rows, and waits for no chunk.)
                time.sleep(took * PAUSE_BETWEEN_CHUNKS)
            # Marked again while it was conducted (a result landed): the request that
            # did may have found the claim taken, so it is this conductor's to do.
            if not due:
                return

    def wait_for_conducting(self, timeout: float) -> None:
        """Return once this process has conducted a run (its next trials may be queued now), or after ``timeout`` seconds."""
        with self._conducted:
            self._conducted.wait(timeout)

    @contextlib.contextmanager
    def _claim(self, run_id: int, wait: bool) -> Iterator[bool]:
        """This process's claim on the run (and, on PostgreSQL, the fleet's): True if held.

        ``wait`` waits for it, unless another thread already does.  That
        thread reads the run's due mark once it has the claim, so after this
        caller's commit, and conducts what this caller would have.  (On
        PostgreSQL, should another server hold the run's advisory lock, that
        server re-reads the mark after its conducting, as it would have for
        this caller.)  Without
        this, every result of a run with a slow conducting parked a worker
        thread on the claim: beside a gp-bo run 39 of the 40 request threads
        waited there, and another run's leases queued for a thread
        (docs/benchmarks.md, "gp-bo beside another run").
        """
        with self._run_locks_guard:
            run_lock = self._run_locks.setdefault(run_id, threading.Lock())
            wait = wait and run_id not in self._claim_waited
            if wait:
                self._claim_waited.add(run_id)
        try:
            acquired = run_lock.acquire(blocking=wait)
        finally:
            if wait:
                with self._run_locks_guard:
                    self._claim_waited.discard(run_id)
        if not acquired:
            yield False
            return
        try:
            if self._db.is_sqlite:  # one process: BEGIN IMMEDIATE guards any other
                yield True
                return
            with self._db.write_engine.connect() as connection:
                claimed = connection.execute(text("SELECT pg_try_advisory_lock(:cls, :run)"), {"cls": CONDUCTOR_LOCK_CLASS, "run": run_id}).scalar()
                connection.commit()
                try:
                    yield bool(claimed)
                finally:
                    if claimed:
                        connection.execute(text("SELECT pg_advisory_unlock(:cls, :run)"), {"cls": CONDUCTOR_LOCK_CLASS, "run": run_id})
                        connection.commit()
        finally:
            run_lock.release()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.conduct_due(wait=False)
            except Exception:  # keep conducting; one bad pass must not stop every run for good
                log.exception("conductor pass failed")
            self._wake.wait(self._interval)
            self._wake.clear()


class ConductAfterResponse:
    """ASGI middleware: the runs a request marked due are conducted once its response has been sent, by the same worker.

    The robot has its answer before any optimizer work starts.  (Starlette's
    TestClient returns only when this is done, so a test's next request
    sees the run advanced, as a robot that polls would a moment later.)
    """

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        due: set[int] = set()
        token = _DUE_IN_THIS_REQUEST.set(due)
        try:
            await self.app(scope, receive, send)
        finally:
            _DUE_IN_THIS_REQUEST.reset(token)
        conductor = getattr(scope["app"].state, "conductor", None)
        if due and conductor is not None:
            await anyio.to_thread.run_sync(conductor.conduct, due)
