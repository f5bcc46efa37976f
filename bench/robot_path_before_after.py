"""A robot's round trip on an earlier revision of the server against this one: same run, same machine, interleaved.

Both servers run from this virtual environment on their own SQLite file; the
earlier revision's code comes from ``git archive`` into a temporary
directory.  Each robot level runs on each server in turn, ``--rounds``
times; figures are medians.  Round trips as in bench/api_roundtrip.py
(lease + heartbeat + result, no trial work in between).  With
``--declared``, a third variant runs on this revision's server: robots
whose lease requests carry today's daemon declaration and session id.

    python bench/robot_path_before_after.py --before 62277aa --json out/robot_path_before_after.json
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import api_roundtrip  # noqa: E402
from _common import OPERATOR_TOKEN, ServedProcess, machine, write_json  # noqa: E402

from evohil.demo import free_port, wait_until_healthy  # noqa: E402
from evohil.operator_client import OperatorClient  # noqa: E402

REPOSITORY = Path(__file__).resolve().parent.parent


def checkout(revision: str, into: Path) -> Path:
    archive = subprocess.run(["git", "-C", str(REPOSITORY), "archive", revision], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def start_server(tree: Path, database_url: str) -> tuple[subprocess.Popen, ServedProcess]:
    port = free_port()
    # The tree first on the path: `-m evohil` and its `server` package come from it, not from the installed copy.
    env = {**os.environ, "EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN, "EVOHIL_DATABASE_URL": database_url, "EVOHIL_LEASE_SECONDS": "120", "PYTHONPATH": str(tree)}
    process = subprocess.Popen(
        [sys.executable, "-m", "evohil", "server", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    wait_until_healthy(url, process)
    return process, ServedProcess(url, process.pid)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", required=True, help="the earlier revision (any git revision)")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--levels", default="1,8,32")
    parser.add_argument("--trips", type=int, default=320, help="round trips per level and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--declared", action="store_true", help="also measure this revision with the daemon's declaration and session on every lease")
    args = parser.parse_args()
    levels = [int(x) for x in args.levels.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"before": checkout(args.before, Path(tmp) / "before"), "after": REPOSITORY}
        servers = {name: start_server(tree, f"sqlite:///{tmp}/{name}.db") for name, tree in trees.items()}
        clients = {name: OperatorClient(served.url, OPERATOR_TOKEN) for name, (_, served) in servers.items()}
        figures = []
        try:
            for robots in levels:
                variants = [(name, name, False) for name in trees] + ([("after_declared", "after", True)] if args.declared else [])
                rounds: dict[str, list[dict]] = {variant: [] for variant, _, _ in variants}
                for k in range(args.rounds):
                    for variant, name, declare in variants:
                        rounds[variant].append(
                            api_roundtrip.measure(
                                [servers[name][1]], clients[name], robots, max(1, args.trips // robots), f"{variant}-{robots}-{k}", None, declare=declare
                            )
                        )
                level = {"robots": robots}
                for name, measured in rounds.items():
                    level[name] = {
                        "round_trips_per_s": statistics.median(r["round_trips_per_s"] for r in measured),
                        "round_trips_per_s_by_round": [r["round_trips_per_s"] for r in measured],
                        "server_cpu_ms_per_round_trip": statistics.median(r["cpu_ms_per_round_trip"]["servers"] for r in measured),
                    }
                level["after_vs_before"] = round(level["after"]["round_trips_per_s"] / level["before"]["round_trips_per_s"], 2)
                if args.declared:
                    level["after_declared_vs_before"] = round(level["after_declared"]["round_trips_per_s"] / level["before"]["round_trips_per_s"], 2)
                print(f"{robots:>3} robots: before {level['before']['round_trips_per_s']}, after {level['after']['round_trips_per_s']} round trips/s; "
                      f"server CPU {level['before']['server_cpu_ms_per_round_trip']} -> {level['after']['server_cpu_ms_per_round_trip']} ms", file=sys.stderr)
                figures.append(level)
        finally:
            for client in clients.values():
                client.close()
            for process, _ in servers.values():
                process.terminate()
                process.wait(timeout=20)
    write_json(args.json, {
        "benchmark": "robot_path_before_after",
        "command": " ".join(["python", "bench/robot_path_before_after.py", *sys.argv[1:]]),
        "before": args.before,
        "after": subprocess.run(["git", "-C", str(REPOSITORY), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "store": "sqlite",
        "levels": figures,
        "machine": machine(),
    })


if __name__ == "__main__":
    main()
