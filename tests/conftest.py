"""Shared fixtures: a real SQLite file, the real app, and a clock the tests move."""

from __future__ import annotations

import datetime as dt
import sqlite3
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings

OPERATOR_TOKEN = "evo_test-operator-token"
KIND = "rcx-wallfollower"


class FakeClock:
    def __init__(self) -> None:
        self.now = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.timezone.utc)

    def __call__(self) -> dt.datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += dt.timedelta(seconds=seconds)


class Api:
    """A thin test driver over the real HTTP API."""

    def __init__(self, client: TestClient, db_path: Path, clock: FakeClock) -> None:
        self.client, self.db_path, self.clock = client, db_path, clock
        self.operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}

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
        from server.service.queue import reap_expired_leases

        with self.client.app.state.db.write() as session:
            return reap_expired_leases(session, self.clock())

    def snapshot(self) -> dict[str, list[tuple]]:
        """Every row of every table: 'changes nothing' means this is equal before and after."""
        with sqlite3.connect(self.db_path) as con:
            tables = [r[0] for r in con.execute("select name from sqlite_master where type='table' order by name")]
            return {t: con.execute(f"select * from {t} order by rowid").fetchall() for t in tables}

    def sql(self, query: str, *params) -> list[tuple]:
        with sqlite3.connect(self.db_path) as con:
            return con.execute(query, params).fetchall()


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


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(
        database_url=f"sqlite:///{tmp_path / 'evohil.db'}",
        operator_token=OPERATOR_TOKEN,
        lease_seconds=30.0,
        reap_interval_seconds=3600.0,  # the tests reap by moving the clock, not by waiting
        max_trial_attempts=2,
    )


@pytest.fixture
def api(settings: Settings, clock: FakeClock, tmp_path: Path):
    with TestClient(create_app(settings, clock=clock)) as client:
        yield Api(client, tmp_path / "evohil.db", clock)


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
