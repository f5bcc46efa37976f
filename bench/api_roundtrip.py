"""Trial round-trip overhead through the HTTP API on loopback, on SQLite and on PostgreSQL, with one and two servers.

One round trip = lease + heartbeat + result, as a robot daemon does it, with
no trial work in between: what the server adds to every trial.  Measured
with 1, 8, 32 and 128 concurrent simulated robots (threads of this process,
spread round-robin over the servers) against real uvicorn server processes:

* ``sqlite``, one server (a fresh file; WAL, synchronous=FULL, BEGIN IMMEDIATE);
* ``postgresql``, one server, and two servers on one database (a fresh
  database on the local PostgreSQL, created and dropped here).

The setups run side by side: every level runs on each in turn, twice over
(``--rounds``), and each level reports the median rate of its rounds and
the latencies of all their round trips.  This VM's speed drifts within
minutes (the CPU a round trip costs moved by half between two runs), and
one setup after another would hand that drift to whichever ran last.

After each level the database is checked for double leases (a trial with
two completed leases, or two leases holding it at once).  ``raw_commit_rate``
is one insert and one durable commit per transaction on the same disk as
the SQLite file, measured in the same run; each round trip is three write
transactions, two of them durable (``commits_per_round_trip``).

Each level also reports the CPU a round trip cost in the server processes,
in the robots' HTTP clients (this process's threads, on the same cores) and
in PostgreSQL (all its processes, so nothing else should use it meanwhile), and what the machine's cores
could do at that cost (``cpu_bound_round_trips_per_s``): on a 2-core box
the robots' clients and the database share the cores with the servers,
where in a lab the robots are other machines.

A back-to-back robot is a closed loop: once the server is saturated, a
round trip's latency is queueing (Little's law: 32 robots at 60 round trips
a second wait about 530 ms each, however fast a request is).  So each setup
also has a paced level: ``--paced-robots`` robots offering ``--paced-rate``
round trips a second in all, as robots with trials to run do; its
latencies are what a robot sees under that load.

    python bench/api_roundtrip.py --json out/api_roundtrip.json [--levels 1,8,32,128] [--trips 320] [--paced-robots 32 --paced-rate 20] [--rounds 2]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import httpx
from sqlalchemy import create_engine

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OPERATOR_TOKEN, ServedProcess, ServiceCpu, cpu_seconds, machine, server_processes, summary_ms, write_json  # noqa: E402

from evohil.operator_client import OperatorClient  # noqa: E402

POSTGRES_SERVER = "postgresql+psycopg://postgres@127.0.0.1:5432"
# Lease, heartbeat, result: one write transaction each (server/api/leases.py);
# the heartbeat's is committed without fsync (Database.write(durable=False)),
# so a round trip waits for the disk twice.
WRITE_TRANSACTIONS_PER_ROUND_TRIP = 3
COMMITS_PER_ROUND_TRIP = 2  # durable ones


def robot_loop(
    url: str, token: str, trips: int, timings: list[float], lock: threading.Lock, start: threading.Barrier, interval: float | None = None, phase: float = 0.0,
    declare: bool = False,
) -> None:
    """Round trips back to back, or (``interval``) one every ``interval`` seconds from ``phase`` on, as robots with trials to run.

    ``declare``: each lease request says what measures and names a daemon session, as today's daemon does
    (a server from before issue 14 refuses that body).
    """
    declaration = {"backend": "bench", "simulated": False, "host": "bench", "session": f"bench-session-{token[-12:]}"} if declare else None
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=120) as http:
        start.wait()
        begin = time.perf_counter()
        for k in range(trips):
            if interval is not None:
                time.sleep(max(0.0, begin + phase + k * interval - time.perf_counter()))
            t0 = time.perf_counter()
            lease = http.post("/api/v1/leases", json=declaration) if declare else http.post("/api/v1/leases")
            if lease.status_code == 204:
                return
            lease_id = lease.json()["lease_id"]
            http.post(f"/api/v1/leases/{lease_id}/heartbeat", json={"progress": {"elapsed_s": 1}}).raise_for_status()
            http.post(f"/api/v1/leases/{lease_id}/result", json={"fitness": 1.0, "raw": {}}).raise_for_status()
            elapsed = time.perf_counter() - t0
            with lock:
                timings.append(elapsed)


def _own_cpu() -> float:
    times = os.times()
    return times.user + times.system


def measure(
    servers: list[ServedProcess], client: OperatorClient, robots: int, trips_per_robot: int, level: str, postgres_url: str | None, offered_rate: float | None = None,
    declare: bool = False,
) -> dict:
    """One level: ``robots`` robots back to back (a closed loop: latency is queueing once the server is saturated), or paced at ``offered_rate`` round trips a second in all."""
    urls = [s.url for s in servers]
    tokens = [client.register_robot(f"bench-{level}-{i}", "rcx-wallfollower")["token"] for i in range(robots)]
    # One generation big enough for every robot's trips, so breeding never interferes.
    client.create_run({"name": f"bench-{level}", "ga": {"population_size": max(2, robots * trips_per_robot), "generations": 1}, "noise": "off"})
    timings: list[float] = []
    lock = threading.Lock()
    start = threading.Barrier(robots)
    interval = robots / offered_rate if offered_rate else None
    threads = [
        threading.Thread(
            target=robot_loop,
            args=(urls[i % len(urls)], t, trips_per_robot, timings, lock, start, interval, (interval or 0) * i / robots, declare),
        )
        for i, t in enumerate(tokens)
    ]
    server_pids = [s.pid for s in servers]
    postgresql = ServiceCpu("postgres") if postgres_url else None
    server_cpu, own_cpu = cpu_seconds(server_pids), _own_cpu()
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    server_cpu, own_cpu = cpu_seconds(server_pids) - server_cpu, _own_cpu() - own_cpu
    # Every PostgreSQL process (backends, WAL writer, checkpointer), ended backends included; nothing else uses it meanwhile.
    pg_cpu = postgresql.seconds() if postgresql else 0.0
    trips = len(timings)
    if not trips:
        raise RuntimeError(f"level {level}: no round trip at all (every lease answered 204)")
    summary = summary_ms(timings)
    cpu_ms = {
        "servers": round(1000 * server_cpu / trips, 2),
        "robots": round(1000 * own_cpu / trips, 2),  # the benchmark's own threads: the robots' HTTP clients
        "postgresql": round(1000 * pg_cpu / trips, 2),
    }
    return {
        "robots": robots,
        "round_trips": trips,
        "_timings": timings,  # merged over rounds, then dropped (see merge_rounds)
        **summary,
        "p50_ms": summary["median_ms"],
        "round_trips_per_s": round(trips / wall, 1),
        "cpu_ms_per_round_trip": cpu_ms,
        # What this machine's cores could do if they did nothing but this work.
        "cpu_bound_round_trips_per_s": round((os.cpu_count() or 1) * 1000 / sum(cpu_ms.values()), 1),
    }


def double_leases(database_url: str) -> int:
    """Trials with two completed leases, or held by two leases at once (a lease holds from its grant to its end)."""
    engine = create_engine(database_url)
    try:
        with engine.connect() as con:
            rows = con.exec_driver_sql("select trial_id, state, granted_at, ended_at, deadline from leases order by granted_at").all()
    finally:
        engine.dispose()
    spans, completed = defaultdict(list), defaultdict(int)
    for trial_id, state, granted, ended, deadline in rows:
        spans[trial_id].append((granted, ended or deadline))
        completed[trial_id] += state == "completed"
    overlapping = {t for t, s in spans.items() if any(b[0] < a[1] for a, b in zip(s, s[1:]))}
    return len(overlapping | {t for t, n in completed.items() if n > 1})


def raw_commit_rate(directory: str, seconds: float = 2.0) -> float:
    """Durable commits a second on this disk: one insert, one commit per transaction (WAL, synchronous=FULL, as the server's SQLite)."""
    con = sqlite3.connect(Path(directory) / "commits.db", isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=FULL")
    con.execute("create table t (id integer primary key, v text)")
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        con.execute("BEGIN IMMEDIATE")
        con.execute("insert into t (v) values ('x')")
        con.execute("COMMIT")
        n += 1
    con.close()
    return round(n / (time.perf_counter() - t0), 1)


def raw_commit_rate_postgresql(url: str, seconds: float = 2.0) -> float:
    engine = create_engine(url)
    try:
        with engine.connect() as con:
            con.exec_driver_sql("create table commit_probe (id serial primary key, v text)")
            con.commit()
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                con.exec_driver_sql("insert into commit_probe (v) values ('x')")
                con.commit()
                n += 1
            con.exec_driver_sql("drop table commit_probe")
            con.commit()
    finally:
        engine.dispose()
    return round(n / (time.perf_counter() - t0), 1)


@contextlib.contextmanager
def fresh_postgres() -> str:
    admin = create_engine(f"{POSTGRES_SERVER}/postgres", isolation_level="AUTOCOMMIT")
    name = f"evohil_bench_{uuid.uuid4().hex[:8]}"
    with admin.connect() as con:
        con.exec_driver_sql(f'CREATE DATABASE "{name}"')
    try:
        yield f"{POSTGRES_SERVER}/{name}"
    finally:
        with admin.connect() as con:
            con.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()


@dataclass
class Setup:
    store: str
    servers: int
    database_url: str
    processes: list[ServedProcess]
    client: OperatorClient

    @property
    def postgres_url(self) -> str | None:
        return self.database_url if self.store == "postgresql" else None


def merge_rounds(setup: Setup, rounds: list[dict], **extra) -> dict:
    """One level's rounds as one entry: the median rate, latencies over every round trip of every round."""
    timings = [t for r in rounds for t in r["_timings"]]
    summary = summary_ms(timings)
    cpu = {k: round(statistics.median(r["cpu_ms_per_round_trip"][k] for r in rounds), 2) for k in rounds[0]["cpu_ms_per_round_trip"]}
    return {
        "store": setup.store,
        "servers": setup.servers,
        **extra,
        "robots": rounds[0]["robots"],
        "round_trips": len(timings),
        **summary,
        "p50_ms": summary["median_ms"],
        "round_trips_per_s": round(statistics.median(r["round_trips_per_s"] for r in rounds), 1),
        "round_trips_per_s_by_round": [r["round_trips_per_s"] for r in rounds],
        "cpu_ms_per_round_trip": cpu,
        "cpu_bound_round_trips_per_s": round((os.cpu_count() or 1) * 1000 / sum(cpu.values()), 1),
        "double_leases": double_leases(setup.database_url),
    }


def run_interleaved(setups: list[Setup], robot_levels: list[int], trips: int, rounds: int, paced: tuple[int, float] | None) -> list[dict]:
    """Every level on every setup in turn, ``rounds`` times over: a 2-core VM's speed drifts within minutes, and
    interleaving spreads that drift over the setups instead of handing it to whichever ran last."""
    out = []
    kinds = [(robots, None) for robots in robot_levels] + ([paced] if paced else [])
    for robots, rate in kinds:
        by_setup: dict[int, list[dict]] = defaultdict(list)
        for k in range(rounds):
            for n, setup in enumerate(setups):
                label = f"{setup.store}-{setup.servers}-{robots}-{'paced-' if rate else ''}{k}"
                by_setup[n].append(measure(setup.processes, setup.client, robots, max(1, trips // robots), label, setup.postgres_url, offered_rate=rate))
        for n, setup in enumerate(setups):
            result = merge_rounds(setup, by_setup[n], **({"offered_round_trips_per_s": rate} if rate else {}))
            print(f"{setup.store} x{setup.servers}, {robots:>3} robots{f' paced at {rate}/s' if rate else ''}: p50 {result['p50_ms']} ms, "
                  f"p99 {result['p99_ms']} ms, {result['round_trips_per_s']} trips/s {result['round_trips_per_s_by_round']}, "
                  f"double leases {result['double_leases']}, CPU ms/trip {result['cpu_ms_per_round_trip']}", file=sys.stderr)
            out.append(result)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--trips", type=int, default=320, help="round trips per level")
    parser.add_argument("--levels", default="1,8,32,128")
    parser.add_argument("--rounds", type=int, default=2, help="times each level runs on each setup, interleaved")
    parser.add_argument("--paced-robots", type=int, default=32, help="robots of the paced level (0: none)")
    parser.add_argument(
        "--paced-rate", type=float, default=20.0,
        help="round trips a second the paced robots offer in all (32 rovers with 10 s trials offer 3.2)",
    )
    args = parser.parse_args()
    robot_levels = [int(x) for x in args.levels.split(",")]
    paced = (args.paced_robots, args.paced_rate) if args.paced_robots else None
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(tempfile.TemporaryDirectory())
        commit_rate = raw_commit_rate(tmp)
        databases = [("sqlite", 1, f"sqlite:///{tmp}/bench.db"), ("postgresql", 1, stack.enter_context(fresh_postgres())), ("postgresql", 2, stack.enter_context(fresh_postgres()))]
        commit_rate_pg = raw_commit_rate_postgresql(databases[1][2])
        setups = []
        for store, servers, url in databases:
            processes = stack.enter_context(server_processes(url, servers))
            client = OperatorClient(processes[0].url, OPERATOR_TOKEN)
            stack.callback(client.close)
            setups.append(Setup(store, servers, url, processes, client))
        levels = run_interleaved(setups, robot_levels, args.trips, args.rounds, paced)

    def rate(store: str, servers: int, robots: int) -> float | None:
        return next(
            (lv["round_trips_per_s"] for lv in levels if (lv["store"], lv["servers"], lv["robots"]) == (store, servers, robots) and "offered_round_trips_per_s" not in lv),
            None,
        )

    sqlite_32, pg2_32 = rate("sqlite", 1, 32), rate("postgresql", 2, 32)
    ceiling = commit_rate / COMMITS_PER_ROUND_TRIP
    write_json(args.json, {
        "benchmark": "api_roundtrip",
        "command": " ".join(["python", "bench/api_roundtrip.py", *sys.argv[1:]]),
        "round_trip": "lease + heartbeat + result",
        # Back-to-back robots; the paced level (offered_round_trips_per_s) is in paced_levels.
        "levels": [lv for lv in levels if "offered_round_trips_per_s" not in lv],
        "paced_levels": [lv for lv in levels if "offered_round_trips_per_s" in lv],
        "raw_commit_rate": commit_rate,
        "raw_commit_rate_postgresql": commit_rate_pg,
        "commits_per_round_trip": COMMITS_PER_ROUND_TRIP,
        "write_transactions_per_round_trip": WRITE_TRANSACTIONS_PER_ROUND_TRIP,
        "sqlite_ceiling_round_trips_per_s": round(ceiling, 1),
        "sqlite_best_share_of_ceiling": round(
            max(lv["round_trips_per_s"] for lv in levels if lv["store"] == "sqlite" and "offered_round_trips_per_s" not in lv) / ceiling, 3
        ),
        "postgresql_2_servers_vs_sqlite_at_32_robots": round(pg2_32 / sqlite_32, 2) if sqlite_32 and pg2_32 else None,
        "machine": machine(),
    })


if __name__ == "__main__":
    main()
