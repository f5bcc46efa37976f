"""A robot's lease latency while an operator creates a 10,000-individual run (issue 12: bounded work per request).

Creating a run breeds and stores its first generation in one write
transaction; on SQLite every robot's lease waits behind it.  A real server
process on a fresh SQLite file (or PostgreSQL with ``--postgres``); robots
(threads) lease and post a result back to back on a small run; after a
second, the operator creates the big run.  Reported: how long the creation
took, and the robots' lease latencies while it ran, against the same robots
before it.  Goal (issue 12): p99 < 1 s while the big run is created.

    python bench/big_run_lease_latency.py --json out/big_run_lease_latency.json [--population 10000] [--robots 4]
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

from evohil.operator_client import OperatorClient  # noqa: E402


def robot(url: str, token: str, stop: threading.Event, leases: list[tuple[float, float]], lock: threading.Lock) -> None:
    """Lease and post a result back to back; every lease's (start, seconds)."""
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
            http.post(f"/api/v1/leases/{lease.json()['lease_id']}/result", json={"fitness": 1.0, "raw": {}}).raise_for_status()


def measure(database_url: str, population: int, robots: int) -> dict:
    with server_processes(database_url, 1) as servers:
        url = servers[0].url
        client = OperatorClient(url, OPERATOR_TOKEN)
        tokens = [client.register_robot(f"robot-{i}", "rcx-wallfollower")["token"] for i in range(robots)]
        # Work for the robots for the whole measurement: a run they cannot finish.
        client.create_run({"name": "the robots' run", "ga": {"population_size": 5000, "generations": 1}, "noise": "off"})
        stop, lock, leases = threading.Event(), threading.Lock(), []
        threads = [threading.Thread(target=robot, args=(url, t, stop, leases, lock)) for t in tokens]
        for t in threads:
            t.start()
        time.sleep(2.0)
        started = time.perf_counter()
        # The robots keep leasing their own run's trials (queued first) while this one is bred and stored.
        client.create_run({"name": "big", "ga": {"population_size": population, "generations": 2}, "noise": "off"})
        created = time.perf_counter()
        time.sleep(1.0)
        stop.set()
        for t in threads:
            t.join()
        client.close()
    before = [took for t0, took in leases if t0 < started - 0.2]
    # A lease that was waiting when the creation began, or started during it.
    during = [took for t0, took in leases if t0 + took >= started and t0 <= created]
    return {
        "store": database_url.split(":", 1)[0],
        "population": population,
        "robots": robots,
        "create_seconds": round(created - started, 3),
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
    parser.add_argument("--postgres", help="also on this PostgreSQL database URL (it must be empty)")
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        results.append(measure(f"sqlite:///{tmp}/bench.db", args.population, args.robots))
    if args.postgres:
        results.append(measure(args.postgres, args.population, args.robots))
    for r in results:
        during = r["lease_during"] or {}
        print(f"{r['store']}: created {r['population']} in {r['create_seconds']} s; leases during it: {r['leases_during']}, "
              f"p99 {during.get('p99_ms')} ms, max {during.get('max_ms')} ms", file=sys.stderr)
    write_json(args.json, {
        "benchmark": "big_run_lease_latency",
        "command": " ".join(["python", "bench/big_run_lease_latency.py", *sys.argv[1:]]),
        "goal": "a robot's p99 lease latency < 1 s while the run is created",
        "results": results,
        "machine": machine(),
    })


if __name__ == "__main__":
    main()
