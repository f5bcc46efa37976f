"""Real server and robot-daemon processes on 127.0.0.1, shared by the end-to-end tests."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from evohil.demo import free_port, wait_until_healthy
from evohil.operator_client import OperatorClient

OPERATOR_TOKEN = "evo_e2e-operator"


class ServerProcess:
    """``evohil server`` on a free port: on its own SQLite file, or on ``database_url`` (several may share a PostgreSQL one)."""

    def __init__(self, tmp_path: Path, database_url: str | None = None, name: str = "server", command: list[str] | None = None) -> None:
        """``command``: what starts the server, if not ``python -m evohil server`` (its --host, --port and --log-level follow)."""
        self.command = command or [sys.executable, "-m", "evohil", "server"]
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.db_path = tmp_path / "e2e.db"
        self.database_url = database_url or f"sqlite:///{self.db_path}"
        self.log = open(tmp_path / f"{name}.log", "a")
        self.env = {
            **os.environ,
            "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN,
            "EVOHIL_DATABASE_URL": self.database_url,
            "EVOHIL_LEASE_SECONDS": "6",
            "EVOHIL_REAP_INTERVAL_SECONDS": "0.5",
        }
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        self.process = subprocess.Popen(
            [*self.command, "--host", "127.0.0.1", "--port", str(self.port), "--log-level", "warning"],
            env=self.env, stdout=self.log, stderr=subprocess.STDOUT,
        )
        wait_until_healthy(self.url, self.process, timeout=60)

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=10)

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
        self.log.close()


def start_daemon(
    server: ServerProcess, token: str, outbox: Path, log_path: Path, realtime_factor: float | None = 100, backend: str = "sim-maze",
    options: tuple[str, ...] = (), url: str | None = None,
) -> subprocess.Popen:
    """The daemon as its own process; ``realtime_factor=None`` for a backend without that option (hardware); ``url`` to reach the server another way (a proxy)."""
    options_args = [arg for option in options for arg in ("-o", option)]
    if realtime_factor is not None:
        options_args += ["-o", f"realtime_factor={realtime_factor}"]
    return subprocess.Popen(
        [sys.executable, "-m", "evohil", "robot", "run", "--server", url or server.url, "--token", token, "--backend", backend,
         *options_args, "--outbox", str(outbox), "--poll-seconds", "0.05", "--no-progress"],
        env=server.env, stdout=open(log_path, "w"), stderr=subprocess.STDOUT,
    )


def sql(database: Path | str, query: str, *params) -> list[tuple]:
    """A query with ? placeholders on a server's store: a SQLite file, or a database URL (SQLite or PostgreSQL)."""
    database = str(database)
    if database.startswith("sqlite:///"):
        database = database[len("sqlite:///"):]
    if not database.startswith("postgresql"):
        with sqlite3.connect(database) as con:
            return con.execute(query, params).fetchall()
    from sqlalchemy import create_engine

    engine = create_engine(database)
    try:
        with engine.connect() as con:
            return [tuple(r) for r in con.exec_driver_sql(query.replace("?", "%s"), tuple(params))]
    finally:
        engine.dispose()


def done_results(database: Path | str) -> set[tuple[int, float]]:
    """The done trials' ids and fitnesses; ``database`` as for ``sql``."""
    return set(sql(database, "select id, fitness from trials where state='done'"))


def wait_for(predicate, timeout: float, what: str, processes: tuple = ()) -> None:
    """Poll until ``predicate()``; fail at once if one of ``processes`` has died."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        for process in processes:
            if process.poll() is not None:
                raise AssertionError(f"a process exited with code {process.returncode} while waiting for {what}")
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def restart_server_mid_run(server: ServerProcess, run_id: int, processes: tuple = (), timeout: float = 180) -> tuple[set[int], dict]:
    """SIGKILL the server, start it again on the same database, wait for the run to end: (ids of the trials done at the kill, the run)."""
    server.kill()
    at_kill = {trial_id for trial_id, _ in done_results(server.database_url)}
    server.start()
    client = OperatorClient(server.url, OPERATOR_TOKEN)
    try:
        wait_for(lambda: client.run(run_id)["state"] != "running", timeout, "the run to end", processes=processes)
        return at_kill, client.run(run_id)
    finally:
        client.close()
