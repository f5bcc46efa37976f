"""CMA-ES end to end: server process -> queue -> robot daemon process -> sim-function, through a server SIGKILL.

The server is killed while a batch is half measured and started again on the
same database (SQLite or PostgreSQL).  The restarted server must continue the very same search:
every candidate CMA-ES asks for, before and after the kill, equals the one an
uninterrupted run with the same seed asks for (the sim-function trials are
noise-free, so the same genomes give the same fitness).
"""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from conftest import STORES, Api
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, done_results, restart_server_mid_run, sql, start_daemon, wait_for
from robot_kinds.function_nd import to_point
from server.app import create_app
from sim_fallback.functions import evaluate

pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]

RUN = {
    "name": "e2e cmaes",
    "optimizer": "cmaes",
    "robot_kind": "function-nd",
    "kind_options": {"function": "rosenbrock", "dimension": 4},
    "cmaes": {"popsize": 6, "max_generations": 6},
    "seed": 11,
}


def asked(database) -> list[tuple[int, int, list[float]]]:
    return [(n, g, json.loads(genome)) for n, g, genome in sql(database, "select number, generation, genome from individuals order by number")]


def uninterrupted(settings, clock, tmp_path) -> list[tuple[int, int, list[float]]]:
    # On SQLite whichever store the interrupted run used: a seed asks the same candidates on both.
    other = settings.model_copy(update={"database_url": f"sqlite:///{tmp_path / 'uninterrupted.db'}"})
    with TestClient(create_app(other, clock=clock)) as client:
        api = Api(client, tmp_path / "uninterrupted.db", clock)
        token = api.register_robot("f1", "function-nd")
        run = api.create_run(**RUN)
        while (response := api.lease(token)).status_code == 200:
            lease = response.json()
            api.result(token, lease["lease_id"], evaluate("rosenbrock", to_point(lease["genome"], "rosenbrock")))
        assert api.run(run["id"])["state"] == "completed"
    return asked(tmp_path / "uninterrupted.db")


def test_cmaes_runs_through_the_daemon_and_resumes_after_a_server_sigkill_with_the_same_asks(tmp_path, database_url, settings, clock):
    server = ServerProcess(tmp_path, database_url)
    server.start()
    daemon = None
    try:
        client = OperatorClient(server.url, OPERATOR_TOKEN)
        token = client.register_robot("f1", "function-nd", "simulated")["token"]
        run = client.create_run(RUN)
        client.close()
        # realtime_factor 4: a 1 s trial takes 0.25 s, so the kill lands inside a batch.
        daemon = start_daemon(server, token, tmp_path / "outbox", tmp_path / "robot.log", realtime_factor=4, backend="sim-function")
        wait_for(lambda: len(done_results(server.database_url)) >= 9, 120, "half of the second batch", processes=(daemon,))
        at_kill, shown = restart_server_mid_run(server, run["id"], processes=(daemon,))
    finally:
        if daemon is not None:
            daemon.terminate()
            daemon.wait(timeout=20)
        server.stop()

    assert 6 < len(at_kill) < 36, "the kill did not land mid-run"
    assert shown["state"] == "completed" and shown["end_reason"] == "pycma stopped: maxiter 6"
    assert shown["real_trials"] == 36 and shown["direction"] == "minimize"
    assert asked(server.database_url) == uninterrupted(settings, clock, tmp_path)
    stored = sql(server.database_url, "select i.genome, t.fitness from trials t join individuals i on i.id = t.individual_id where t.state = 'done'")
    for genome, fitness in stored:
        assert fitness == evaluate("rosenbrock", to_point(json.loads(genome), "rosenbrock"))
