"""The database handle: engines, sessions and the SQLite settings that make it safe.

SQLite has no ``SELECT ... FOR UPDATE``.  Two workers that read a queued trial
and then write it would both get it (optuna #820, #4002).  So every write
transaction here starts with ``BEGIN IMMEDIATE``: it takes SQLite's write lock
up front, writers queue behind each other (``busy_timeout``), and a
read-then-write inside one transaction is safe.  Reads use a second engine
with plain deferred transactions so dashboards never block robots; WAL mode
lets those readers run beside a writer.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

BUSY_TIMEOUT_MS = 30_000
# PostgreSQL connections a server keeps open (the thread pool runs at most 40 requests at once).
POOL_SIZE = 20
# Execution option of a write transaction whose commit need not reach the disk (Database.write).
NON_DURABLE = "evohil_non_durable"


def _configure_sqlite(engine: Engine, immediate: bool) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:  # pragma: no cover - exercised by every test
        # Let SQLAlchemy's "begin" event (below) issue BEGIN, not pysqlite.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        # FULL: a committed result survives power loss too, not only a crash.
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection) -> None:
        # The safety level can only change outside a transaction, so a
        # non-durable write sets it just before its BEGIN, and the next
        # durable write on the same connection sets it back.
        relaxed = connection.connection.info
        if connection.get_execution_options().get(NON_DURABLE):
            connection.exec_driver_sql("PRAGMA synchronous=NORMAL")
            relaxed[NON_DURABLE] = True
        elif relaxed.pop(NON_DURABLE, False):
            connection.exec_driver_sql("PRAGMA synchronous=FULL")
        connection.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")


SERVER_NAME_PREFIX = "evohil-server-"


def default_server_name() -> str:
    """A name for a database handle that is not a server (tools, benchmarks): host and pid."""
    return f"{socket.gethostname()[:32]}-{os.getpid()}"


def make_engine(url: str, *, immediate: bool = True, server_name: str | None = None) -> Engine:
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": BUSY_TIMEOUT_MS / 1000})
        _configure_sqlite(engine, immediate)
        return engine
    # The name lets a server starting up see which other servers are connected (expiry.grant_restart_grace).
    connect_args = {"application_name": SERVER_NAME_PREFIX + server_name} if server_name and parsed.get_backend_name() == "postgresql" else {}
    # Kept open: POOL_SIZE connections, and as many more in a burst.  A request
    # beyond what the pool keeps opens a connection and closes it after, and a
    # new PostgreSQL backend costs more CPU than the request (seen as 6 ms of
    # PostgreSQL CPU a round trip at 32 robots with SQLAlchemy's default 5).
    return create_engine(url, pool_pre_ping=True, pool_size=POOL_SIZE, max_overflow=POOL_SIZE, connect_args=connect_args)


class LiveObjectCache:
    """A small LRU of live objects that are expensive to rebuild from their stored state.

    The run service keeps optimizers here (CMA-ES rebuilds by replaying every
    tell), keyed by the digest of the state they are in, so a key can only
    ever find an object in exactly that state.  ``take`` removes the entry:
    the caller mutates the object and ``put``s it back under its new key.
    """

    def __init__(self, max_entries: int = 64) -> None:
        self._entries: OrderedDict[Hashable, Any] = OrderedDict()
        self._max_entries = max_entries
        self._lock = threading.Lock()

    def peek(self, key: Hashable) -> Any | None:
        """The entry, left in place (for values nobody mutates)."""
        with self._lock:
            value = self._entries.get(key)
            if value is not None:
                self._entries.move_to_end(key)
            return value

    def take(self, key: Hashable) -> Any | None:
        with self._lock:
            return self._entries.pop(key, None)

    def put(self, key: Hashable, value: Any) -> None:
        with self._lock:
            self._entries[key] = value
            self._entries.move_to_end(key)
            while len(self._entries) > self._max_entries:
                self._entries.popitem(last=False)


class Database:
    """Write sessions serialise (BEGIN IMMEDIATE); read sessions do not.

    Inside one server process, writers also queue on a lock before BEGIN.
    SQLite's own busy handler polls with sleeps that grow to 100 ms, so under
    contention a waiting writer can sleep long after the lock was freed (seen
    as multi-second p99 round trips with 8 robots); a Python lock wakes the
    next writer at once.  BEGIN IMMEDIATE still guards against other processes.
    """

    def __init__(self, url: str, server_name: str | None = None) -> None:
        self.url = url
        self.server_name = server_name or default_server_name()
        self.write_engine = make_engine(url, immediate=True, server_name=self.server_name)
        # SQLite reads need their own engine (plain BEGIN, not IMMEDIATE); a
        # PostgreSQL server's reads share the writers' pool of connections.
        self.read_engine = make_engine(url, immediate=False, server_name=self.server_name) if self.is_sqlite else self.write_engine
        # Write sessions carry the process's live optimizers (see LiveObjectCache).
        self.optimizer_cache = LiveObjectCache()
        # Both kinds of session share the runs' computed estimates (server/service/estimates.py).
        self.estimates_cache = LiveObjectCache(max_entries=256)
        self._write_sessions = sessionmaker(
            self.write_engine, expire_on_commit=False, info={"optimizer_cache": self.optimizer_cache, "estimates_cache": self.estimates_cache}
        )
        self._read_sessions = sessionmaker(self.read_engine, expire_on_commit=False, info={"estimates_cache": self.estimates_cache})
        # SQLite only: PostgreSQL's writers lock the rows they touch (FOR UPDATE,
        # SKIP LOCKED on a claim) and run side by side, in this process and others.
        self._write_lock = threading.Lock() if self.is_sqlite else contextlib.nullcontext()
        # Called with each write session once it has committed (the conductor is woken this way).
        self.commit_hooks: list[Callable[[Session], None]] = []

    @property
    def is_sqlite(self) -> bool:
        return self.write_engine.dialect.name == "sqlite"

    @property
    def store(self) -> str:
        """The store's name: "sqlite" or "postgresql"."""
        return self.write_engine.dialect.name

    def reachable(self) -> bool:
        """Can a read transaction reach the store now?  For /healthz, so a load balancer can tell."""
        try:
            with self.read_engine.connect() as connection:
                connection.exec_driver_sql("SELECT 1")
            return True
        except Exception:  # any driver error means "not reachable", which is the answer
            return False

    @contextlib.contextmanager
    def write(self, *, durable: bool = True) -> Iterator[Session]:
        """One transaction: committed on success, rolled back on any error.

        ``durable=False`` commits without waiting for the disk: the change
        survives a crash of this process, and may be lost, whole, with a
        power cut or an operating-system crash (SQLite WAL with
        ``synchronous=NORMAL``; PostgreSQL's ``synchronous_commit = off``).
        Only for writes whose loss costs nothing: a heartbeat (a lost one
        only shortens a lease, and a restart gives leases their grace
        anyway).  It saves one of a round trip's three fsyncs.
        """
        with self._write_lock, self._write_sessions() as session, session.begin():
            if not durable:
                if self.is_sqlite:
                    session.connection(execution_options={NON_DURABLE: True})  # BEGIN comes after the pragma
                else:
                    session.execute(text("SET LOCAL synchronous_commit TO OFF"))
            yield session
        for hook in self.commit_hooks:  # committed, and the write lock is free again
            hook(session)

    @contextlib.contextmanager
    def read(self) -> Iterator[Session]:
        """One read transaction that sees one snapshot of the store throughout.

        SQLite's does by itself (WAL).  PostgreSQL's default, READ COMMITTED,
        gives each statement its own: a view built from several queries (a
        run's best individual, looked up in its measurements) could see a
        result in one and not in the other, and answered a 500 (seen in the
        rover's end-to-end test).  So its reads are REPEATABLE READ, which a
        read-only transaction gets without any risk of a serialisation failure.
        """
        with self._read_sessions() as session, session.begin():
            if not self.is_sqlite:
                session.connection(execution_options={"isolation_level": "REPEATABLE READ"})
            yield session

    def dispose(self) -> None:
        self.write_engine.dispose()
        self.read_engine.dispose()
