"""Shared fixtures: a real SQLite file (or a real PostgreSQL database), the real app, and a clock the tests move.

A test module runs on both stores with
``pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)``.
PostgreSQL is the local server (127.0.0.1:5432, trust auth, user postgres):
one fresh database per test session, created here and dropped at the end,
its tables emptied before each test.  Without a reachable server the
PostgreSQL tests are skipped, unless EVOHIL_REQUIRE_POSTGRES=1 (CI on a
machine that has one), when they fail.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import sqlite3
import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings

OPERATOR_TOKEN = "evo_test-operator-token"
KIND = "rcx-wallfollower"
STORES = ["sqlite", "postgresql"]
POSTGRES_SERVER = os.environ.get("EVOHIL_TEST_POSTGRES", "postgresql+psycopg://postgres@127.0.0.1:5432")


class FakeClock:
    def __init__(self) -> None:
        self.now = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.timezone.utc)

    def __call__(self) -> dt.datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += dt.timedelta(seconds=seconds)


class Api:
    """A thin test driver over the real HTTP API."""

    def __init__(self, client: TestClient, db_path: Path | str, clock: FakeClock) -> None:
        # db_path: the SQLite file, or a PostgreSQL URL
        self.client, self.db_path, self.clock = client, db_path, clock
        self.operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
        self.store = "postgresql" if str(db_path).startswith("postgresql") else "sqlite"

    @staticmethod
    def bearer(token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}

    def register_robot(self, name: str, kind: str = KIND) -> str:
        response = self.client.post("/api/v1/robots", json={"name": name, "kind": kind}, headers=self.operator)
        assert response.status_code == 201, response.text
        return response.json()["token"]

    def create_run(self, **config) -> dict:
        if config.get("optimizer", "bitstring-ga") == "bitstring-ga":
            config.setdefault("ga", {"population_size": 4, "generations": 3})
            # These tests pin the seed's GA and its trial accounting; the noise-aware
            # default (extra trials, estimates) is tested with its own configs (test_noise_runs.py).
            config.setdefault("noise", "off")
        response = self.client.post("/api/v1/runs", json=config, headers=self.operator)
        assert response.status_code == 201, response.text
        return response.json()

    def run(self, run_id: int) -> dict:
        return self.client.get(f"/api/v1/runs/{run_id}", headers=self.operator).json()

    def optimizer_state(self, run_id: int) -> dict:
        """The run's optimizer's state now, rebuilt from the stored snapshot and the asks and tells after it (no cache)."""
        from server.service.optimizer_store import rebuild_optimizer
        from server.store.models import Run

        with self.client.app.state.db.read() as session:
            return rebuild_optimizer(session, session.get(Run, run_id)).state_dict()

    def lease(self, token: str):
        return self.client.post("/api/v1/leases", headers=self.bearer(token))

    def lease_ok(self, token: str) -> dict:
        response = self.lease(token)
        assert response.status_code == 200, response.text
        return response.json()

    def heartbeat(self, token: str, lease_id: int, progress: dict | None = None):
        return self.client.post(f"/api/v1/leases/{lease_id}/heartbeat", json={"progress": progress}, headers=self.bearer(token))

    def result(self, token: str, lease_id: int, fitness, raw: dict | None = None):
        return self.client.post(f"/api/v1/leases/{lease_id}/result", json={"fitness": fitness, "raw": raw or {}}, headers=self.bearer(token))

    def failure(self, token: str, lease_id: int, reason: str):
        return self.client.post(f"/api/v1/leases/{lease_id}/failure", json={"reason": reason}, headers=self.bearer(token))

    def reap(self) -> int:
        """What the server's background reaper does, at the fake clock's time."""
        from server.service.expiry import reap_expired_leases

        with self.client.app.state.db.write() as session:
            reaped = reap_expired_leases(session, self.clock())
        self.client.app.state.conductor.conduct_due()  # the reaper's commit wakes the conductor; here it is done before the test goes on
        return reaped

    def snapshot(self) -> dict[str, list[tuple]]:
        """Every row of every table: 'changes nothing' means this is equal before and after."""
        if self.store == "postgresql":
            from sqlalchemy import create_engine, inspect

            engine = create_engine(str(self.db_path))
            try:
                with engine.connect() as con:
                    tables = sorted(inspect(con).get_table_names())
                    return {t: [tuple(r) for r in con.exec_driver_sql(f"select * from {t} order by 1")] for t in tables}
            finally:
                engine.dispose()
        with sqlite3.connect(self.db_path) as con:
            tables = [r[0] for r in con.execute("select name from sqlite_master where type='table' order by name")]
            return {t: con.execute(f"select * from {t} order by rowid").fetchall() for t in tables}

    def sql(self, query: str, *params) -> list[tuple]:
        """A query with ? placeholders, on either store."""
        if self.store == "postgresql":
            from sqlalchemy import create_engine

            engine = create_engine(str(self.db_path))
            try:
                with engine.begin() as con:  # committed: a test may change rows too
                    result = con.exec_driver_sql(query.replace("?", "%s"), tuple(params))
                    return [tuple(r) for r in result] if result.returns_rows else []
            finally:
                engine.dispose()
        with sqlite3.connect(self.db_path) as con:
            return con.execute(query, params).fetchall()


def from_json(value):
    """A JSON column as a query reads it: text on SQLite, already decoded by psycopg on PostgreSQL.

    (Every JSON column here holds an object or null, never a bare JSON string.)
    """
    return json.loads(value) if isinstance(value, (str, bytes)) else value


def as_datetime(value: dt.datetime | str) -> dt.datetime:
    """A timestamp column as a query reads it: ISO text on SQLite, a datetime on PostgreSQL."""
    return dt.datetime.fromisoformat(value) if isinstance(value, str) else value


def store_location(database_url: str) -> Path | str:
    """What ``Api`` takes for a database URL: the SQLite file, or the PostgreSQL URL itself."""
    prefix = "sqlite:///"
    return Path(database_url[len(prefix):]) if database_url.startswith(prefix) else database_url


@pytest.fixture(scope="session")
def maze():
    """The seed's hexagonal maze, built once (about half a second)."""
    from sim_fallback.maze import default_maze

    return default_maze()


@pytest.fixture(scope="session")
def open_field():
    from sim_fallback.maze import MazeWorld

    return MazeWorld.open_field()


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture(scope="session")
def postgres_database():
    """A fresh PostgreSQL database for this test session: its URL (dropped at the end)."""
    from sqlalchemy import create_engine

    admin = create_engine(f"{POSTGRES_SERVER}/postgres", isolation_level="AUTOCOMMIT")
    name = f"evohil_test_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    try:
        with admin.connect() as con:
            con.exec_driver_sql(f'CREATE DATABASE "{name}"')
    except Exception as exc:
        admin.dispose()
        if os.environ.get("EVOHIL_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"EVOHIL_REQUIRE_POSTGRES=1 but no PostgreSQL at {POSTGRES_SERVER}: {exc}")
        pytest.skip(f"no PostgreSQL reachable at {POSTGRES_SERVER} ({type(exc).__name__}); set EVOHIL_TEST_POSTGRES to point at one")
    try:
        yield f"{POSTGRES_SERVER}/{name}"
    finally:
        with admin.connect() as con:
            con.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()


def _empty_postgres(url: str) -> None:
    from sqlalchemy import create_engine, inspect

    engine = create_engine(url)
    try:
        with engine.begin() as con:
            tables = [t for t in inspect(con).get_table_names() if t != "alembic_version"]
            if tables:
                con.exec_driver_sql(f"TRUNCATE {', '.join(tables)} RESTART IDENTITY CASCADE")
    finally:
        engine.dispose()


@pytest.fixture
def store(request) -> str:
    """The store a test runs on: "sqlite" unless its module parametrises it (see the module doc)."""
    return getattr(request, "param", "sqlite")


@pytest.fixture
def database_url(store: str, tmp_path: Path, request) -> str:
    if store == "sqlite":
        return f"sqlite:///{tmp_path / 'evohil.db'}"
    url = request.getfixturevalue("postgres_database")
    _empty_postgres(url)
    return url


@pytest.fixture
def settings(database_url: str) -> Settings:
    return Settings(
        database_url=database_url,
        operator_token=OPERATOR_TOKEN,
        lease_seconds=30.0,
        reap_interval_seconds=3600.0,  # the tests reap by moving the clock, not by waiting
        max_trial_attempts=2,
    )


@pytest.fixture
def api(settings: Settings, clock: FakeClock, tmp_path: Path, store: str):
    with TestClient(create_app(settings, clock=clock)) as client:
        yield Api(client, tmp_path / "evohil.db" if store == "sqlite" else settings.database_url, clock)


class LiveServer:
    """The real app under uvicorn on a free 127.0.0.1 port, in a background thread."""

    def __init__(self, settings: Settings, clock: FakeClock | None = None) -> None:
        import socket
        import threading

        import uvicorn

        # Bound here and handed to uvicorn, so no other process can take the
        # port between choosing it and listening on it.
        self._socket = socket.socket()
        self._socket.bind(("127.0.0.1", 0))
        self.port = self._socket.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        app = create_app(settings, clock=clock) if clock else create_app(settings)
        self.app = app
        self._server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on"))
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._socket]}, daemon=True)

    def __enter__(self) -> "LiveServer":
        import time

        self._thread.start()
        deadline = time.monotonic() + 30
        while not self._server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=15)
        self._socket.close()


@pytest.fixture
def live_server(settings: Settings):
    with LiveServer(settings) as server:
        yield server
