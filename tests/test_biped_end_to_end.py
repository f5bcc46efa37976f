"""Biped FSM evolution end to end: server process -> steady-state queue -> three daemon processes (sim-biped, MuJoCo).

The three simulated robots run at different paces (a 6 s trial takes 0.2,
0.5 and 1.5 s of wall time), as a fleet of real robots finishing at
different times would.  With no generation barrier, a robot that finishes
gets the next offspring at once: none waits for the slow one.  The server
is SIGKILLed mid-run and started again on the same database (SQLite or PostgreSQL); the run must
still end with every evaluation measured once and told once.
"""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict

import pytest

from conftest import STORES, as_datetime
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, done_results, restart_server_mid_run, sql, start_daemon, wait_for
from robot_kinds.biped import WALK_KIND

pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]

EVALUATIONS = 36
RUN = {
    "name": "e2e biped",
    "optimizer": "steady-state",
    "robot_kind": WALK_KIND,
    "steady_state": {"population_size": 8, "max_evaluations": EVALUATIONS},
    "seed": 5,
}
PACES = {"fast": 30.0, "medium": 12.0, "slow": 4.0}  # realtime factors: 6 s trials in 0.2, 0.5 and 1.5 s


def idle_gaps(database) -> dict[str, list[float]]:
    """Per robot, the seconds between the end of one of its leases and the grant of its next."""
    rows = sql(database, "select r.name, l.granted_at, l.ended_at from leases l join robots r on r.id = l.robot_id order by l.id")
    by_robot = defaultdict(list)
    for name, granted, ended in rows:
        by_robot[name].append((as_datetime(granted), as_datetime(ended) if ended else None))
    return {
        name: [(nxt[0] - prev[1]).total_seconds() for prev, nxt in zip(leases, leases[1:]) if prev[1] is not None]
        for name, leases in by_robot.items()
    }


def test_three_robots_at_different_paces_stay_busy_and_a_server_sigkill_loses_nothing(tmp_path, database_url):
    server = ServerProcess(tmp_path, database_url)
    server.start()
    daemons = []
    try:
        client = OperatorClient(server.url, OPERATOR_TOKEN)
        tokens = {name: client.register_robot(name, WALK_KIND, "simulated")["token"] for name in PACES}
        run = client.create_run(RUN)
        client.close()
        for name, pace in PACES.items():
            daemons.append(start_daemon(server, tokens[name], tmp_path / f"outbox-{name}", tmp_path / f"{name}.log", realtime_factor=pace, backend="sim-biped"))
        # The kill lands after half the evaluations: enough trials before it to compare the robots' paces.
        wait_for(lambda: len(done_results(server.database_url)) >= EVALUATIONS // 2, 120, "half the evaluations", processes=tuple(daemons))
        at_kill, shown = restart_server_mid_run(server, run["id"], processes=tuple(daemons))
        assert len(at_kill) < EVALUATIONS
        assert shown["state"] == "completed", shown["end_reason"]
        assert shown["end_reason"] == f"{EVALUATIONS} evaluations, the limit"

        db = server.database_url
        per_individual = sql(
            db,
            "select i.number, count(t.id) from individuals i join trials t on t.individual_id = i.id and t.state = 'done' "
            "where i.purpose = 'search' group by i.id",
        )
        told = sql(db, "select count(*) from individuals where purpose = 'search' and told = ?", True)[0][0]
        done_by = dict(sql(db, "select t.id, r.name from trials t join robots r on r.id = t.robot_id where t.state = 'done'"))
        per_robot = {name: sum(1 for robot in done_by.values() if robot == name) for name in PACES}
        before_kill = {name: sum(1 for trial_id in at_kill if done_by[trial_id] == name) for name in PACES}
        # Every evaluation measured exactly once and told once: nothing lost at the kill, nothing measured twice.
        assert sorted(n for n, _ in per_individual) == list(range(EVALUATIONS)) and all(c == 1 for _, c in per_individual)
        assert told == EVALUATIONS
        # Before the kill, the fast robot did more than the slow one (7.5 times its pace): nobody waited for the slow one.
        # Counted before the kill only: after it each daemon waits a random, growing back-off until the server is
        # back, so a busy machine can leave the fast one idle the longest (CI once saw fast 8, slow 10 in all).
        # Not "more than medium" (2.5 times): a fall ends a trial early, so medium can come out ahead.
        assert before_kill["fast"] > before_kill["slow"], before_kill
        assert min(per_robot.values()) >= 1, per_robot
        gaps = idle_gaps(db)
        # Outside the restart, a robot waits for its next trial far less than the slow robot's trial (1.5 s), which a barrier would cost it.
        assert sorted(gaps["fast"])[len(gaps["fast"]) * 3 // 4] < 0.5, gaps["fast"]

        shown_cli = subprocess.run(
            [sys.executable, "-m", "evohil", "run", "show", str(run["id"]), "--server", server.url],
            capture_output=True, text=True, env=server.env, timeout=60,
        )
        assert shown_cli.returncode == 0, shown_cli.stderr
        assert "best FSM: " in shown_cli.stdout and "state 1: if z" in shown_cli.stdout
    finally:
        for daemon in daemons:
            daemon.terminate()
        for daemon in daemons:
            daemon.wait(timeout=30)
        server.stop()
