"""Helpers shared by the benchmarks: machine description and JSON output."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

OPERATOR_TOKEN = "evo_bench-operator"


def machine() -> dict:
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    }


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    if not ordered:
        return float("nan")
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


def summary_ms(seconds: list[float]) -> dict:
    ms = [s * 1000 for s in seconds]
    return {
        "median_ms": round(statistics.median(ms), 3),
        "p90_ms": round(percentile(ms, 0.90), 3),
        "p99_ms": round(percentile(ms, 0.99), 3),
        "max_ms": round(max(ms), 3),
    }


def write_json(path: str | None, figures: dict) -> None:
    text = json.dumps(figures, indent=2)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)
    print(text)


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None  # gone


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU these processes have used so far (Linux /proc; a process gone is skipped)."""
    ticks = os.sysconf("SC_CLK_TCK")
    fields = [f for f in map(_stat, pids) if f is not None]
    return sum(int(f[11]) + int(f[12]) for f in fields) / ticks  # utime, stime (fields 14 and 15 of stat)


def pids_named(command: str) -> list[int]:
    """Every process whose command name is ``command`` (e.g. the local PostgreSQL's)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if (entry / "comm").read_text().strip() == command:
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


class ServiceCpu:
    """CPU of a service's processes over an interval, the ones that ended in it included.

    Its processes' own CPU, plus what the children that ended in the interval
    had used (their parent's cutime and cstime), less what those had used
    before it: the local PostgreSQL's backends come and go with the servers'
    connection pools.
    """

    def __init__(self, command: str) -> None:
        self.command = command
        self._start = self._snapshot()

    def _snapshot(self) -> tuple[dict[int, float], float]:
        ticks = os.sysconf("SC_CLK_TCK")
        own, ended = {}, 0.0
        pids = pids_named(self.command)
        for pid in pids:
            fields = _stat(pid)
            if fields is None:
                continue
            own[pid] = (int(fields[11]) + int(fields[12])) / ticks
            if int(fields[1]) not in pids:  # the service's root process: its ended children's CPU
                ended += (int(fields[13]) + int(fields[14])) / ticks
        return own, ended

    def seconds(self) -> float:
        (before, ended_before), (after, ended_after) = self._start, self._snapshot()
        live = sum(cpu - before.get(pid, 0.0) for pid, cpu in after.items())
        gone = sum(cpu for pid, cpu in before.items() if pid not in after)
        return live + (ended_after - ended_before) - gone


@dataclass(frozen=True)
class ServedProcess:
    url: str
    pid: int


@contextlib.contextmanager
def server_processes(database_url: str, count: int = 1, lease_seconds: float = 120) -> Iterator[list[ServedProcess]]:
    """``count`` real `evohil server` processes on 127.0.0.1 sharing ``database_url``."""
    from evohil.demo import free_port, wait_until_healthy

    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN, "EVOHIL_DATABASE_URL": database_url, "EVOHIL_LEASE_SECONDS": str(lease_seconds)}
    servers, urls = [], []
    try:
        for _ in range(count):
            port = free_port()
            servers.append(subprocess.Popen(
                [sys.executable, "-m", "evohil", "server", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
            ))
            urls.append(f"http://127.0.0.1:{port}")
        for url, server in zip(urls, servers):
            wait_until_healthy(url, server)
        yield [ServedProcess(url, server.pid) for url, server in zip(urls, servers)]
    finally:
        for server in servers:
            server.terminate()
        for server in servers:
            server.wait(timeout=20)


@contextlib.contextmanager
def server_process(lease_seconds: float = 120) -> Iterator[str]:
    """A real `evohil server` process on 127.0.0.1 with a fresh SQLite file; yields its URL."""
    from evohil.demo import free_port, wait_until_healthy

    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN, "EVOHIL_DATABASE_URL": f"sqlite:///{tmp}/bench.db",
               "EVOHIL_LEASE_SECONDS": str(lease_seconds)}
        server = subprocess.Popen(
            [sys.executable, "-m", "evohil", "server", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
        )
        try:
            wait_until_healthy(url, server)
            yield url
        finally:
            server.terminate()
            server.wait(timeout=20)


@contextlib.contextmanager
def local_run(config: dict, robot_kind: str) -> Iterator[tuple]:
    """A run of ``config`` on a fresh SQLite file in tmpfs with one robot of the kind, in this process: (database, run id, robot id).

    For benchmarks that measure through the run service and queue with ``measure_queued_trials``, no server.
    """
    from server.schemas import parse_run_config
    from server.service import runs
    from server.service.robots import register_robot
    from server.store.db import Database
    from server.store.migrate import upgrade

    with tempfile.TemporaryDirectory(dir="/dev/shm" if os.path.isdir("/dev/shm") else None) as tmp:
        url = f"sqlite:///{tmp}/bench.db"
        upgrade(url)
        db = Database(url)
        try:
            with db.write() as session:
                run_id = runs.create_run(session, parse_run_config(config), default_max_attempts=3).id
                robot_id = register_robot(session, "bench-rover", robot_kind)[0].id
            yield db, run_id, robot_id
        finally:
            db.dispose()
