"""What one result of a steady-state FSM run costs the server, by population size.

Each result of a steady-state run is told at once, so the optimizer's state
(the population of FSMs, the candidates out) is saved after every single
result, in the result's transaction and under the server's write lock.  This
measures a robot's result round trip (POST .../result, the breeding and the
save it triggers) against a real uvicorn server process on a SQLite file,
for populations of 40 (our benchmark's size) and 400 (the seed's), during
the initial population and once breeding runs.

    python bench/steady_state_server.py --json out/steady_state_server.json [--offspring 150]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import OPERATOR_TOKEN, machine, server_process, summary_ms, write_json  # noqa: E402

from evohil.operator_client import OperatorClient  # noqa: E402

KIND = "biped-walk"


def fitness_of(genome: dict) -> float:
    return float(len(genome["states"])) + genome["states"][0]["variables"][17]  # inside biped-walk's range


def measure(url: str, client: OperatorClient, population: int, offspring: int) -> dict:
    token = client.register_robot(f"bench-{population}", KIND)["token"]
    run = client.create_run({"name": f"bench-{population}", "optimizer": "steady-state", "robot_kind": KIND,
                             "steady_state": {"population_size": population, "max_evaluations": population + offspring}})
    initial, bred = [], []
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as http:
        while (lease := http.post("/api/v1/leases")).status_code == 200:
            body = lease.json()
            t0 = time.perf_counter()
            http.post(f"/api/v1/leases/{body['lease_id']}/result", json={"fitness": fitness_of(body["genome"]), "raw": {}}).raise_for_status()
            (initial if len(initial) < population else bred).append(time.perf_counter() - t0)
    assert client.run(run["id"])["state"] == "completed"
    return {"population": population, "initial_results": summary_ms(initial), "offspring_results": summary_ms(bred),
            "offspring_per_second": round(len(bred) / sum(bred), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json")
    parser.add_argument("--offspring", type=int, default=150)
    args = parser.parse_args()
    with server_process() as url:
        client = OperatorClient(url, OPERATOR_TOKEN)
        levels = [measure(url, client, population, args.offspring) for population in (40, 400)]
    small, large = levels
    write_json(args.json, {
        "machine": machine(),
        "command": " ".join(["python", "bench/steady_state_server.py", *sys.argv[1:]]),
        "levels": levels,
        "offspring_median_ratio_400_to_40": round(large["offspring_results"]["median_ms"] / small["offspring_results"]["median_ms"], 2),
    })


if __name__ == "__main__":
    main()
