"""End to end: a real uvicorn server process and real robot-daemon processes on 127.0.0.1.

The server is killed with SIGKILL in the middle of the run and started again
on the same database (a SQLite file, or a PostgreSQL database).  Nothing posted may be lost, nothing may be stored
twice, and every stored fitness must be the one its genome and start pose
really produce (no result credited to the wrong trial).  A robot's PC killed
with SIGKILL in the middle of a trial costs that trial's attempt, not the run.
"""

from __future__ import annotations

import signal

import pytest

from conftest import STORES
from evohil.operator_client import OperatorClient
from processes import OPERATOR_TOKEN, ServerProcess, done_results, sql, start_daemon, wait_for
from sim_fallback.maze import simulate_trial

pytestmark = [pytest.mark.e2e, pytest.mark.parametrize("store", STORES, indirect=True)]


@pytest.fixture
def server(tmp_path, database_url):
    proc = ServerProcess(tmp_path, database_url)
    proc.start()
    yield proc
    proc.stop()


# Each trial starts from the pose its seed draws, so that the checks below can
# recompute every credited fitness from its genome and seed alone: they test
# that no number is lost or corrupted between the robot and the store.
SEEDED_POSES = ("placement=seeded",)


def test_two_daemons_complete_a_run_through_a_server_sigkill(server, tmp_path):
    client = OperatorClient(server.url, OPERATOR_TOKEN)
    daemons = []
    try:
        for i in range(2):
            token = client.register_robot(f"sim-{i}", "rcx-wallfollower", "simulated")["token"]
            daemons.append(start_daemon(server, token, tmp_path / f"outbox-{i}", tmp_path / f"robot-{i}.log", options=SEEDED_POSES))
        run = client.create_run({"name": "e2e", "seed": 4, "ga": {"population_size": 6, "generations": 3}, "noise": "off"})
        client.close()

        wait_for(lambda: len(done_results(server.database_url)) >= 4, 120, "the first results", processes=tuple(daemons))
        server.kill()
        acknowledged_before_kill = done_results(server.database_url)
        # The daemons finish their trials against a dead server: results go to their outboxes.
        wait_for(lambda: "Connection refused" in "".join(
            (tmp_path / f"robot-{i}.log").read_text() for i in range(2)), 60, "a post to the dead server", processes=tuple(daemons))
        server.start()

        client = OperatorClient(server.url, OPERATOR_TOKEN)
        wait_for(lambda: client.run(run["id"])["state"] == "completed", 180, "the run to complete", processes=tuple(daemons))
        shown = client.run(run["id"])
        client.close()
    finally:
        for d in daemons:
            d.terminate()
        for d in daemons:
            d.wait(timeout=20)

    after = done_results(server.database_url)
    assert acknowledged_before_kill <= after, "a result acknowledged before the kill was lost"
    db = server.database_url
    per_individual = sql(
        db,
        "select i.id, i.genome, i.fitness, count(t.id), max(t.trial_seed), max(t.trial_seconds) "
        "from individuals i join trials t on t.individual_id = i.id and t.state = 'done' group by i.id",
    )
    individuals = sql(db, "select count(*) from individuals")[0][0]
    result_events = sql(db, "select count(*) from trial_events where event = 'result'")[0][0]
    assert shown["state"] == "completed" and individuals == 18
    assert len(per_individual) == 18, "every individual has a measured trial"
    assert all(count == 1 for _, _, _, count, _, _ in per_individual), "no individual was credited twice"
    assert result_events == len(after) == 18
    for _, genome, fitness, _, seed, seconds in per_individual:
        assert fitness == simulate_trial(genome, seed=seed, duration_s=seconds).rotation_count
    for i in range(2):
        assert list((tmp_path / f"outbox-{i}").glob("lease-*.json")) == [], "an undelivered report was left behind"
    logs = "".join((tmp_path / f"robot-{i}.log").read_text() for i in range(2))
    assert "Connection refused" in logs, "no result had to wait in an outbox while the server was down"


def test_a_robot_killed_mid_trial_costs_one_attempt_and_another_robot_finishes_the_run(server, tmp_path):
    client = OperatorClient(server.url, OPERATOR_TOKEN)
    slow_token = client.register_robot("dies", "rcx-wallfollower", "simulated")["token"]
    fast_token = client.register_robot("survives", "rcx-wallfollower", "simulated")["token"]
    run = client.create_run({"name": "robot-dies", "seed": 5, "ga": {"population_size": 4, "generations": 2}, "noise": "off"})
    # 50 s at 5x real time: 10 s per trial, long enough to be caught mid-trial.
    doomed = start_daemon(server, slow_token, tmp_path / "outbox-dies", tmp_path / "robot-dies.log", realtime_factor=5, options=SEEDED_POSES)
    survivor = None
    db = server.database_url

    def heartbeated_lease() -> tuple | None:
        rows = sql(
            db,
            "select l.id, l.trial_id from leases l join robots r on r.id = l.robot_id "
            "where r.name = 'dies' and l.state = 'active' and l.progress is not null",
        )
        return rows[0] if rows else None

    try:
        wait_for(lambda: heartbeated_lease() is not None, 60, "the doomed robot to report progress", processes=(doomed,))
        lease_id, trial_id = heartbeated_lease()
        doomed.send_signal(signal.SIGKILL)  # the lab PC loses power: no failure report, no goodbye
        doomed.wait(timeout=10)
        survivor = start_daemon(server, fast_token, tmp_path / "outbox-survives", tmp_path / "robot-survives.log", options=SEEDED_POSES)
        wait_for(lambda: client.run(run["id"])["state"] == "completed", 180, "the run to complete", processes=(survivor,))
    finally:
        for process in (doomed, survivor):
            if process is not None and process.poll() is None:
                process.terminate()
                process.wait(timeout=20)
        client.close()

    lease_state = sql(db, "select state from leases where id = ?", lease_id)[0][0]
    trial = sql(
        db,
        "select t.state, t.attempt, r.name, t.fitness, t.trial_seed, t.trial_seconds, i.genome from trials t "
        "join robots r on r.id = t.robot_id join individuals i on i.id = t.individual_id where t.id = ?",
        trial_id,
    )[0]
    events = [e for (e,) in sql(db, "select event from trial_events where trial_id = ? order by id", trial_id)]
    credited = sql(db, "select count(*), count(distinct individual_id) from trials where run_id = ? and state = 'done'", run["id"])[0]
    individuals = sql(db, "select count(*) from individuals where run_id = ?", run["id"])[0][0]
    assert lease_state == "expired", "the dead robot's lease ran out"
    state, attempt, robot, fitness, seed, seconds, genome = trial
    assert (state, robot) == ("done", "survives") and attempt >= 2, "the same trial was run again, by the other robot"
    assert events[:3] == ["leased", "lease-expired", "requeued"] and events.count("result") == 1
    assert fitness == simulate_trial(genome, seed=seed, duration_s=seconds).rotation_count
    assert credited == (individuals, individuals) == (8, 8), "every individual credited once, none twice"
    outbox = tmp_path / "outbox-dies"
    assert outbox.is_dir() and not list(outbox.glob("lease-*.json")), "the dead robot had measured nothing to keep"
