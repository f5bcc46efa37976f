"""Several server processes on one PostgreSQL database, eight robot daemons spread across them, one server SIGKILLed.

Two ``evohil server`` processes share a fresh PostgreSQL database; four
simulated robots talk to each.  Mid-run, one server is SIGKILLed and
started again on the same database and port; its robots keep their results
in their outboxes meanwhile.  The run must complete with every trial leased
to one robot at a time, every result stored once, and every generation bred
once.
"""

from __future__ import annotations

from collections import defaultdict

import pytest
from sqlalchemy import create_engine

from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, start_daemon, wait_for

pytestmark = pytest.mark.e2e

POPULATION, GENERATIONS = 12, 4
RUN = {"name": "fleet", "seed": 6, "ga": {"population_size": POPULATION, "generations": GENERATIONS}, "noise": "off"}


def rows(url: str, query: str) -> list[tuple]:
    engine = create_engine(url)
    try:
        with engine.connect() as con:
            return [tuple(r) for r in con.exec_driver_sql(query)]
    finally:
        engine.dispose()


def overlapping_leases(url: str) -> list[int]:
    """Trials that two leases held at the same moment (a lease holds from its grant to its end, or its deadline while active)."""
    by_trial = defaultdict(list)
    for trial_id, granted, ended, deadline in rows(url, "select trial_id, granted_at, ended_at, deadline from leases order by granted_at"):
        by_trial[trial_id].append((granted, ended or deadline))
    return [t for t, spans in by_trial.items() if any(later[0] < earlier[1] for earlier, later in zip(spans, spans[1:]))]


def test_two_servers_on_postgresql_survive_a_sigkill_with_eight_robots(postgres_database, tmp_path):
    # The session's database is emptied per test by the api fixture; this test migrates it itself via the servers.
    from conftest import _empty_postgres

    _empty_postgres(postgres_database)
    servers = [ServerProcess(tmp_path, postgres_database, name=f"server-{k}") for k in range(2)]
    for server in servers:
        server.start()
    daemons = []
    try:
        client = OperatorClient(servers[0].url, OPERATOR_TOKEN)
        tokens = [client.register_robot(f"sim-{i}", "rcx-wallfollower", "simulated")["token"] for i in range(8)]
        run = client.create_run(RUN)
        client.close()
        for i, token in enumerate(tokens):
            daemons.append(start_daemon(servers[i % 2], token, tmp_path / f"outbox-{i}", tmp_path / f"robot-{i}.log", realtime_factor=100))
        done = lambda: rows(postgres_database, "select count(*) from trials where state = 'done'")[0][0]  # noqa: E731
        wait_for(lambda: done() >= POPULATION, 120, "the first generation's results", processes=tuple(daemons))
        servers[1].kill()
        at_kill = done()
        servers[1].start()
        watcher = OperatorClient(servers[0].url, OPERATOR_TOKEN)
        wait_for(lambda: watcher.run(run["id"])["state"] != "running", 240, "the run to end", processes=tuple(daemons))
        shown = watcher.run(run["id"])
        watcher.close()
        assert shown["state"] == "completed", shown["end_reason"]
        assert at_kill < POPULATION * GENERATIONS

        individuals = rows(postgres_database, "select generation, count(*) from individuals group by generation order by generation")
        assert individuals == [(g, POPULATION) for g in range(GENERATIONS)]  # every generation bred once, in full
        trials = rows(postgres_database, "select individual_id, state, count(*) from trials group by individual_id, state")
        measured = [(i, n) for i, state, n in trials if state == "done"]
        assert len(measured) == POPULATION * GENERATIONS and all(n == 1 for _, n in measured)  # every result stored once
        completed_leases = rows(postgres_database, "select trial_id, count(*) from leases where state = 'completed' group by trial_id")
        assert all(n == 1 for _, n in completed_leases) and len(completed_leases) == POPULATION * GENERATIONS
        assert overlapping_leases(postgres_database) == []  # no trial on two robots at once
        results = rows(postgres_database, "select count(*) from trial_events where event = 'result'")[0][0]
        assert results == POPULATION * GENERATIONS  # no result counted twice
        robots = rows(postgres_database, "select count(distinct robot_id) from trials where state = 'done'")[0][0]
        assert robots == 8
    finally:
        for daemon in daemons:
            daemon.terminate()
        for daemon in daemons:
            daemon.wait(timeout=30)
        for server in servers:
            server.stop()
