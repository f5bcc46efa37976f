"""Trial round-trip overhead through the HTTP API on loopback.

One round trip = lease + heartbeat + result, as a robot daemon does it, with
no trial work in between: what the server adds to every trial.  Measured
with 1, 8 and 32 concurrent simulated robots against a real uvicorn server
process on a SQLite file (WAL, synchronous=FULL, BEGIN IMMEDIATE).

    python bench/api_roundtrip.py --json out/api_roundtrip.json
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OPERATOR_TOKEN, machine, server_process, summary_ms, write_json  # noqa: E402

from evohil.operator_client import OperatorClient  # noqa: E402


def robot_loop(url: str, token: str, trips: int, timings: list[float], lock: threading.Lock, start: threading.Barrier) -> None:
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as http:
        start.wait()
        for _ in range(trips):
            t0 = time.perf_counter()
            lease = http.post("/api/v1/leases")
            if lease.status_code == 204:
                return
            lease_id = lease.json()["lease_id"]
            http.post(f"/api/v1/leases/{lease_id}/heartbeat", json={"progress": {"elapsed_s": 1}}).raise_for_status()
            http.post(f"/api/v1/leases/{lease_id}/result", json={"fitness": 1.0, "raw": {}}).raise_for_status()
            elapsed = time.perf_counter() - t0
            with lock:
                timings.append(elapsed)


def measure(url: str, client: OperatorClient, robots: int, trips_per_robot: int, level: int) -> dict:
    tokens = [client.register_robot(f"bench-{level}-{i}", "rcx-wallfollower")["token"] for i in range(robots)]
    # One generation big enough for every robot's trips, so breeding never interferes.
    client.create_run({"name": f"bench-{robots}", "ga": {"population_size": robots * trips_per_robot, "generations": 1}})
    timings: list[float] = []
    lock = threading.Lock()
    start = threading.Barrier(robots)
    threads = [threading.Thread(target=robot_loop, args=(url, t, trips_per_robot, timings, lock, start)) for t in tokens]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return {"robots": robots, "round_trips": len(timings), **summary_ms(timings), "round_trips_per_s": round(len(timings) / wall, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--trips", type=int, default=320, help="round trips per concurrency level")
    parser.add_argument("--levels", default="1,8,32")
    args = parser.parse_args()

    with server_process() as url:
        client = OperatorClient(url, OPERATOR_TOKEN)
        levels = []
        for level, robots in enumerate(int(x) for x in args.levels.split(",")):
            result = measure(url, client, robots, max(1, args.trips // robots), level)
            print(f"{robots:>3} robots: median {result['median_ms']} ms, p99 {result['p99_ms']} ms, {result['round_trips_per_s']} trips/s", file=sys.stderr)
            levels.append(result)
    base = levels[0]["median_ms"]
    for level in levels:
        level["median_vs_1_robot"] = round(level["median_ms"] / base, 2)
    write_json(args.json, {"benchmark": "api_roundtrip", "round_trip": "lease + heartbeat + result", "database": "sqlite (WAL, synchronous=FULL)", "levels": levels, "machine": machine()})


if __name__ == "__main__":
    main()
