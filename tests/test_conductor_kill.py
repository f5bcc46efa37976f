"""A SIGKILL while the conductor is inside a tell (issue 25), on a real server process, on SQLite and PostgreSQL.

The tell of ``bench/_slow_tell_server.py``'s optimizer (the seed's GA whose
tell sleeps) is slow enough to kill the server inside it.  The robot's
results were answered before; after the kill they are all stored, the run is
still due, and the restarted server breeds exactly the generation that the
GA, asked and told directly, breeds from the same results.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import httpx
import pytest

from conftest import STORES
from evolution.bitstring_ga import BitStringGA
from evolution.optimizer import Evaluation
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, sql, wait_for
from robot_kinds import get_kind
from server.schemas import parse_run_config

pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]

REPO = Path(__file__).resolve().parents[1]
TELL_SECONDS = 3.0
SLOW_TELL_SERVER = [sys.executable, str(REPO / "bench" / "_slow_tell_server.py"), str(TELL_SECONDS)]
CONFIG = {"ga": {"population_size": 4, "generations": 3}, "noise": "off", "seed": 11}


def _fitness(genome: str) -> float:
    return float(genome.count("1"))


def test_a_sigkill_inside_the_tell_loses_nothing_and_the_restarted_server_breeds_what_the_ga_breeds(tmp_path, database_url):
    server = ServerProcess(tmp_path, database_url, command=SLOW_TELL_SERVER)
    server.start()
    try:
        operator = OperatorClient(server.url, OPERATOR_TOKEN)
        token = operator.register_robot("r1", "rcx-wallfollower")["token"]
        run_id = operator.create_run({**CONFIG, "optimizer": "slow-tell-ga"})["id"]
        operator.close()
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as robot:
            for _ in range(4):  # the whole of generation 0
                lease = robot.post("/api/v1/leases").json()
                started = time.monotonic()
                answer = robot.post(f"/api/v1/leases/{lease['lease_id']}/result", json={"fitness": _fitness(lease["genome"]), "raw": {}})
                assert answer.status_code == 200 and time.monotonic() - started < TELL_SECONDS / 2, "the result waited for the tell"
        time.sleep(TELL_SECONDS / 3)  # the conductor is inside the tell now
        server.kill()
        assert sql(server.database_url, "select count(*) from trials where run_id = ? and state = 'done'", run_id) == [(4,)]
        assert sql(server.database_url, "select count(*) from individuals where run_id = ?", run_id) == [(4,)], "bred before the kill"
        assert sql(server.database_url, "select count(*) from runs where id = ? and due_at is not null", run_id) == [(1,)]

        server.start()
        wait_for(lambda: sql(server.database_url, "select count(*) from individuals where run_id = ?", run_id) == [(8,)],
                 timeout=60, what="the restarted server's conductor breeding generation 1")
        bred = [g for (g,) in sql(server.database_url, "select genome from individuals where run_id = ? and generation = 1 order by number", run_id)]
    finally:
        server.stop()

    kind = get_kind("rcx-wallfollower")
    ga = BitStringGA(parse_run_config(CONFIG).ga, kind.genome_space({}), kind.direction({}), CONFIG["seed"])
    first = ga.ask(4)
    ga.tell([Evaluation(c.number, _fitness(c.genome)) for c in first])
    assert bred == [c.genome for c in ga.ask(4)]
