"""A robot's lease latency while an operator creates a 10,000-individual run (issues 12 and 25: bounded work per request).

Creating a run breeds its first generation before its write transaction,
stores the first chunk of it in that transaction, and the conductor stores
the rest a chunk a transaction after the answer (server/service/batches.py);
on SQLite every robot's lease waits behind each of those transactions.  A
real server process on a fresh SQLite file (or PostgreSQL with
``--postgres``); robots (threads) lease and post a result on a small run,
back to back or with a simulated trial between (``--trial-seconds``); after
two seconds, the operator creates the big run.  Reported: how long the
creation's request took, how long until the whole generation was stored, and
the robots' lease latencies meanwhile, against the same robots before it.
Goals: p99 < 1 s (issue 12), < 100 ms on SQLite (issue 25).

    python bench/big_run_lease_latency.py --json out/big_run_lease_latency.json [--population 10000] [--robots 4] [--trial-seconds 0 0.2] [--postgres]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OPERATOR_TOKEN, machine, server_processes, summary_ms, write_json  # noqa: E402
from api_roundtrip import fresh_postgres  # noqa: E402

from evohil.operator_client import OperatorClient  # noqa: E402


def robot(url: str, token: str, trial_seconds: float, stop: threading.Event, leases: list[tuple[float, float]], lock: threading.Lock) -> None:
    """Lease, wait ``trial_seconds`` (the trial), post a result; every lease's (start, seconds)."""
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=120) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            lease = http.post("/api/v1/leases")
            took = time.perf_counter() - t0
            if lease.status_code == 204:
                time.sleep(0.05)
                continue
            lease.raise_for_status()
            with lock:
                leases.append((t0, took))
            if trial_seconds:
                time.sleep(trial_seconds)
            http.post(f"/api/v1/leases/{lease.json()['lease_id']}/result", json={"fitness": 1.0, "raw": {}}).raise_for_status()


def measure(database_url: str, population: int, robots: int, trial_seconds: float) -> dict:
    with server_processes(database_url, 1) as servers:
        url = servers[0].url
        client = OperatorClient(url, OPERATOR_TOKEN)
        tokens = [client.register_robot(f"robot-{i}", "rcx-wallfollower")["token"] for i in range(robots)]
        # Work for the robots for the whole measurement: a run they cannot finish.
        theirs = client.create_run({"name": "the robots' run", "ga": {"population_size": 5000, "generations": 1}, "noise": "off"})
        while client.run(theirs["id"])["storing"] is not None:  # stored whole before the robots start: "before" is the steady state
            time.sleep(0.05)
        stop, lock, leases = threading.Event(), threading.Lock(), []
        threads = [threading.Thread(target=robot, args=(url, t, trial_seconds, stop, leases, lock)) for t in tokens]
        for t in threads:
            t.start()
        time.sleep(2.0)
        started = time.perf_counter()
        # The robots keep leasing their own run's trials (queued first) while this one is bred and stored.
        big = client.create_run({"name": "big", "ga": {"population_size": population, "generations": 2}, "noise": "off"})
        created = time.perf_counter()
        while client.run(big["id"])["storing"] is not None:  # the conductor stores the rest after the answer
            time.sleep(0.02)
        stored = time.perf_counter()
        time.sleep(1.0)
        stop.set()
        for t in threads:
            t.join()
        client.close()
    before = [took for t0, took in leases if t0 < started - 0.2]
    # A lease that was waiting when the creation began, or started before the generation was stored whole.
    during = [took for t0, took in leases if t0 + took >= started and t0 <= stored]
    return {
        "store": database_url.split(":", 1)[0],
        "population": population,
        "robots": robots,
        "trial_seconds": trial_seconds,
        "create_seconds": round(created - started, 3),
        "stored_seconds": round(stored - started, 3),
        "leases_before": len(before),
        "lease_before": summary_ms(before) if before else None,
        "leases_during": len(during),
        "lease_during": summary_ms(during) if during else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--population", type=int, default=10_000)
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--postgres", action="store_true", help="also on PostgreSQL, a fresh database each time (on 127.0.0.1:5432)")
    parser.add_argument("--trial-seconds", type=float, nargs="+", default=[0.0, 0.2],
                        help="each robot's simulated trial between lease and result; 0: back to back (default: both 0 and 0.2)")
    args = parser.parse_args()
    results = []
    for trial_seconds in args.trial_seconds:
        with tempfile.TemporaryDirectory() as tmp:
            results.append(measure(f"sqlite:///{tmp}/bench.db", args.population, args.robots, trial_seconds))
        if args.postgres:
            with fresh_postgres() as url:
                results.append(measure(url, args.population, args.robots, trial_seconds))
    for r in results:
        during = r["lease_during"] or {}
        before = r["lease_before"] or {}
        print(f"{r['store']}, trials of {r['trial_seconds']} s: answered in {r['create_seconds']} s, stored whole in {r['stored_seconds']} s; "
              f"leases during it: {r['leases_during']}, p99 {during.get('p99_ms')} ms, max {during.get('max_ms')} ms "
              f"(before: p99 {before.get('p99_ms')} ms)", file=sys.stderr)
    write_json(args.json, {
        "benchmark": "big_run_lease_latency",
        "command": " ".join(["python", "bench/big_run_lease_latency.py", *sys.argv[1:]]),
        "goal": "a robot's p99 lease latency < 1 s while the run is created (issue 12), < 100 ms on SQLite (issue 25)",
        "results": results,
        "machine": machine(),
    })


if __name__ == "__main__":
    main()
