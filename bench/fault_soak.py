"""A run of simulated robots through a faulty network, with server SIGKILLs on top (issue 29).

Three robot daemons (real `evohil robot run` processes, the simulated maze
robot, each trial a 50 s trial at 50x) reach a real `evohil server` only
through ``sim_fallback.network.FaultProxy``, which drops answers after the
server carried out the request, cuts answers part-way, resets connections and
adds latency.  Meanwhile the server is killed with SIGKILL and started again
on the same database, several times per run.  On SQLite and on PostgreSQL.

Reported per store, and checked by tests/test_fault_soak.py:

* ``lost``: individuals of the run without a measured trial once it ended,
  plus reports left undelivered in a daemon's outbox;
* ``doubled``: individuals measured more than once, and result events beyond
  the done trials;
* ``wasted_measurements``: results the server refused as stale because the
  trial was measured again meanwhile (nothing lost for the run, robot time lost);
* ``wrong``: stored fitnesses that are not what their genome and start pose
  produce (a result credited to the wrong trial);
* ``max_concurrent_leases_per_robot``: the most leases one robot held at one
  moment (from the leases' grant and end times);
* ``max_trial_wait_s``: the longest a trial took from its first grant to its
  result: a stranded lease shows here as lease periods;
* ``dropped_responses`` and the proxy's other counts, ``kills``, and whether
  every daemon was still running at the end.

Goals: 0 lost, 0 doubled, 0 wrong, 0 wasted, at most 1 lease per robot at a
time, the longest wait at most a lease period + 10 s, and no daemon exited.

    python bench/fault_soak.py --json out/fault_soak.json [--runs 2] [--kills 4] [--no-postgres]
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import random
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the end-to-end tests' server and daemon processes
from _common import machine, write_json  # noqa: E402
from api_roundtrip import fresh_postgres  # noqa: E402
from processes import OPERATOR_TOKEN, ServerProcess, start_daemon  # noqa: E402

from evohil.operator_client import OperatorClient  # noqa: E402
from sim_fallback.maze import simulate_trial  # noqa: E402
from sim_fallback.network.fault_proxy import FaultProxy, FaultRates  # noqa: E402

LEASE_SECONDS = 6.0  # tests/processes.py's ServerProcess
ROBOTS = 3
# Per response or connection; about one request in ten goes wrong one way or another.
RATES = FaultRates(drop_response=0.05, cut_response=0.03, reset=0.03, delay=0.2, delay_seconds=(0.0, 0.3))


def soak(database_url: str, workdir: Path, *, kills: int, seed: int, population: int = 8, generations: int = 3, timeout_s: float = 300) -> dict:
    """One run through the proxy with ``kills`` server SIGKILLs; the figures for it."""
    rng = random.Random(seed)
    server = ServerProcess(workdir, database_url)  # killed and started again on one port
    assert float(server.env["EVOHIL_LEASE_SECONDS"]) == LEASE_SECONDS
    proxy = FaultProxy(server.port, RATES, seed=seed)
    daemons: list[subprocess.Popen] = []
    outboxes = [workdir / f"outbox-{i}" for i in range(ROBOTS)]
    killed = 0
    try:
        server.start()
        proxy.start()
        client = OperatorClient(server.url, OPERATOR_TOKEN)  # the operator talks to the server directly
        tokens = [client.register_robot(f"soak-{i}", "rcx-wallfollower", "simulated")["token"] for i in range(ROBOTS)]
        run = client.create_run({"name": "fault soak", "seed": seed, "ga": {"population_size": population, "generations": generations}, "noise": "off"})
        client.close()
        for i, token in enumerate(tokens):
            daemons.append(start_daemon(server, token, outboxes[i], workdir / f"robot-{i}.log", realtime_factor=50, options=("placement=seeded",), url=proxy.url))
        started = time.monotonic()
        state = "running"
        while time.monotonic() - started < timeout_s:
            time.sleep(rng.uniform(1.5, 4.0))
            if killed < kills:
                server.kill()
                killed += 1
                time.sleep(rng.uniform(0.0, 1.0))  # the daemons meet a dead server for a moment
                server.start()
            client = OperatorClient(server.url, OPERATOR_TOKEN)
            try:
                state = client.run(run["id"])["state"]
            finally:
                client.close()
            if state != "running" and killed >= kills:
                break
        # What the robots still had to say is delivered before counting: a report in an outbox is not lost yet.
        deadline = time.monotonic() + 30
        while any(list(box.glob("lease-*.json")) for box in outboxes) and time.monotonic() < deadline:
            time.sleep(0.2)
        daemons_alive = sum(d.poll() is None for d in daemons)
        figures = count(database_url, run["id"], outboxes)
    finally:
        for daemon in daemons:
            daemon.terminate()
        for daemon in daemons:
            try:
                daemon.wait(timeout=20)
            except subprocess.TimeoutExpired:
                daemon.kill()
        proxy.stop()
        server.stop()
    return {"run_state": state, "kills": killed, "daemons": ROBOTS, "daemons_alive_at_end": daemons_alive, **figures, **proxy.counts.as_dict()}


def count(database_url: str, run_id: int, outboxes: list[Path]) -> dict:
    """The soak's checks, read from the store itself."""
    from sqlalchemy import create_engine, text

    engine = create_engine(database_url)
    try:
        with engine.connect() as con:
            individuals = con.execute(text("select id, genome from individuals where run_id = :r"), {"r": run_id}).all()
            done = con.execute(
                text("select individual_id, fitness, trial_seed, trial_seconds from trials where run_id = :r and state = 'done'"), {"r": run_id}
            ).all()
            result_events = con.execute(text("select count(*) from trial_events where run_id = :r and event = 'result'"), {"r": run_id}).scalar()
            leases = con.execute(
                text("select l.robot_id, l.trial_id, l.granted_at, coalesce(l.ended_at, l.deadline), l.state from leases l "
                     "join trials t on t.id = l.trial_id where t.run_id = :r"), {"r": run_id}
            ).all()
            finished = dict(con.execute(text("select id, finished_at from trials where run_id = :r and state = 'done'"), {"r": run_id}).all())
            events = defaultdict(int)
            for event, n in con.execute(text("select event, count(*) from trial_events where run_id = :r group by event"), {"r": run_id}):
                events[event] = n
    finally:
        engine.dispose()
    genomes = dict(individuals)
    measured = defaultdict(list)
    for individual_id, fitness, trial_seed, trial_seconds in done:
        measured[individual_id].append((fitness, trial_seed, trial_seconds))
    undelivered = sum(len(list(box.glob("lease-*.json"))) for box in outboxes)
    refused = sum(len(list((box / "rejected").glob("*.json"))) for box in outboxes)
    wrong = sum(
        fitness != simulate_trial(genomes[i], seed=trial_seed, duration_s=trial_seconds).rotation_count
        for i, rows in measured.items() for fitness, trial_seed, trial_seconds in rows
    )
    first_grant: dict[int, dt.datetime] = {}
    for _robot, trial_id, granted, _ended, _state in leases:
        first_grant[trial_id] = min(first_grant.get(trial_id, granted), granted)
    waits = [(_as_datetime(finished[t]) - _as_datetime(first_grant[t])).total_seconds() for t in finished if t in first_grant]
    return {
        "individuals": len(genomes),
        "measured": len(measured),
        "lost": sum(1 for i in genomes if i not in measured) + undelivered,
        "undelivered_reports": undelivered,
        # Measurements the server refused (stale: another robot measured the trial meanwhile): robot time thrown away.
        "wasted_measurements": refused,
        "doubled": sum(len(rows) - 1 for rows in measured.values()) + max(0, result_events - len(done)),
        "wrong": wrong,
        "leases": len(leases),
        "max_concurrent_leases_per_robot": max_concurrent(leases),
        "max_trial_wait_s": round(max(waits, default=0.0), 2),
        "lease_seconds": LEASE_SECONDS,
        "events": {k: events[k] for k in ("lease-granted-again", "lease-abandoned", "lease-expired", "lease-handed-back", "robot-failure", "requeued")},
    }


def _as_datetime(value) -> dt.datetime:
    """A timestamp as the store returns it: a datetime (PostgreSQL) or ISO text (SQLite)."""
    moment = value if isinstance(value, dt.datetime) else dt.datetime.fromisoformat(str(value))
    return moment if moment.tzinfo else moment.replace(tzinfo=dt.timezone.utc)


def max_concurrent(leases) -> int:
    """The most leases one robot held at once: a sweep over each robot's grant (+1) and end (-1) times."""
    by_robot = defaultdict(list)
    for robot, _trial, granted, ended, _state in leases:
        by_robot[robot] += [(_as_datetime(granted), 1), (_as_datetime(ended), -1)]
    most = 0
    for moments in by_robot.values():
        held = 0
        for _moment, step in sorted(moments, key=lambda m: (m[0], m[1])):  # an end before a grant at the same instant
            held += step
            most = max(most, held)
    return most


@contextlib.contextmanager
def store(name: str) -> Iterator[str]:
    if name == "postgresql":
        with fresh_postgres() as url:
            yield url
    else:
        with tempfile.TemporaryDirectory() as tmp:
            yield f"sqlite:///{tmp}/soak.db"


def goals_met(result: dict) -> bool:
    return (
        result["run_state"] == "completed" and result["lost"] == 0 and result["doubled"] == 0 and result["wrong"] == 0
        and result["max_concurrent_leases_per_robot"] <= 1 and result["max_trial_wait_s"] <= result["lease_seconds"] + 10
        and result["daemons_alive_at_end"] == result["daemons"] and result["wasted_measurements"] == 0
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--runs", type=int, default=2, help="runs per store")
    parser.add_argument("--kills", type=int, default=4, help="server SIGKILLs per run")
    parser.add_argument("--population", type=int, default=8)
    parser.add_argument("--generations", type=int, default=3)
    parser.add_argument("--no-postgres", action="store_true")
    args = parser.parse_args()
    stores = ["sqlite"] if args.no_postgres else ["sqlite", "postgresql"]
    results = []
    for name in stores:
        for run in range(args.runs):
            with store(name) as url, tempfile.TemporaryDirectory() as work:
                figures = soak(url, Path(work), kills=args.kills, seed=run + 1, population=args.population, generations=args.generations)
            figures = {"store": name, "seed": run + 1, **figures, "goals_met": goals_met(figures)}
            print(figures, flush=True)
            results.append(figures)
    totals = {key: sum(r[key] for r in results) for key in ("kills", "dropped_responses", "cut_responses", "resets", "lost", "doubled", "wrong", "wasted_measurements")}
    write_json(args.json, {
        "benchmark": "fault_soak",
        "command": "python bench/fault_soak.py " + " ".join(sys.argv[1:]),
        "runs": len(results),
        **totals,
        "max_concurrent_leases_per_robot": max(r["max_concurrent_leases_per_robot"] for r in results),
        "max_trial_wait_s": max(r["max_trial_wait_s"] for r in results),
        "goals_met": all(r["goals_met"] for r in results),
        "results": results,
        "rates": RATES.__dict__,
        "machine": machine(),
    })


if __name__ == "__main__":
    main()
