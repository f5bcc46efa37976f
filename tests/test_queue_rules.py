"""Every rule of the trial queue, each pinned by a test, on SQLite and on PostgreSQL."""

from __future__ import annotations

import json
import threading

import pytest

from server.service import queue, results
from server.schemas import TrialResult
from server.store.db import Database
from server.service.robots import mark_robot_seen, register_robot
from server.schemas import parse_run_config
from server.service.runs import create_run
from conftest import STORES

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

GENOME_FREE = "0" * 64


def leased_pair(api):
    token = api.register_robot("r1")
    run = api.create_run()
    return token, run, api.lease_ok(token)


# ---- leasing ---------------------------------------------------------------------------


def test_lease_returns_trial_with_genome_decoded_parameters_and_deadline(api):
    token, run, lease = leased_pair(api)
    assert lease["run_id"] == run["id"] and lease["attempt"] == 1
    assert len(lease["genome"]) == 64 and set(lease["genome"]) <= {"0", "1"}
    assert [row["state"] for row in lease["decoded"]] == [f"S{i}" for i in range(1, 10)]
    assert lease["trial_seconds"] == 50.0
    assert lease["heartbeat_seconds"] == pytest.approx(10.0)


def test_empty_queue_answers_204(api):
    token = api.register_robot("r1")
    assert api.lease(token).status_code == 204


def test_two_robots_never_hold_the_same_trial(database_url):
    """Eight threads race for 40 trials: every trial is leased exactly once.

    Half the threads use a second Database handle, as a second server process
    would: its writers do not share the first handle's in-process lock, so
    only SQLite's BEGIN IMMEDIATE keeps the claims apart, and on PostgreSQL
    (no in-process lock at all) the claim's FOR UPDATE SKIP LOCKED.
    """
    url = database_url
    from server.store.migrate import upgrade

    upgrade(url)
    db = Database(url)
    with db.write() as s:
        create_run(s, parse_run_config({"ga": {"population_size": 40, "generations": 1}}), default_max_attempts=3)
        robot_ids = [register_robot(s, f"robot-{i}", "rcx-wallfollower")[0].id for i in range(8)]
    policy = queue.QueuePolicy(lease_seconds=60)
    from server.store.models import utcnow

    claimed: list[int] = []
    lock = threading.Lock()
    start = threading.Barrier(len(robot_ids))

    other_process = Database(url)
    handles = {rid: (db if n % 2 else other_process) for n, rid in enumerate(robot_ids)}

    def robot_loop(robot_id: int) -> None:
        start.wait()
        while True:
            with handles[robot_id].write() as s:
                now = utcnow()
                robot = mark_robot_seen(s, robot_id, now)
                leased = queue.lease_next_trial(s, robot, policy, now)
                trial_id = leased.trial_id if leased else None
            if trial_id is None:
                return
            with handles[robot_id].write() as s:  # a robot holds one trial at a time: measured, then the next
                results.record_result(s, robot, leased.lease_id, TrialResult(fitness=1.0), utcnow())
            with lock:
                claimed.append(trial_id)

    threads = [threading.Thread(target=robot_loop, args=(rid,)) for rid in robot_ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(claimed) == 40
    assert len(set(claimed)) == 40
    db.dispose()
    other_process.dispose()


# ---- expiry ----------------------------------------------------------------------------


def test_heartbeat_extends_the_lease(api):
    token, _, lease = leased_pair(api)
    api.clock.advance(20)
    ack = api.heartbeat(token, lease["lease_id"], {"elapsed_s": 20}).json()
    api.clock.advance(20)  # 40 s after the lease, 20 s after the heartbeat: still alive
    assert api.heartbeat(token, lease["lease_id"]).status_code == 200
    assert ack["abort"] is False
    stored = api.sql("select progress from leases where id=?", lease["lease_id"])[0][0]
    assert (json.loads(stored) if isinstance(stored, str) else stored) == {"elapsed_s": 20}  # JSON text on SQLite, decoded on PostgreSQL


def test_expired_lease_requeues_the_trial_with_the_next_attempt(api):
    token, _, first = leased_pair(api)
    other = api.register_robot("r2")
    api.clock.advance(31)
    second = api.lease_ok(other)  # leasing reaps first
    assert second["trial_id"] == first["trial_id"]
    assert second["attempt"] == 2
    events = [e for (e,) in api.sql("select event from trial_events where trial_id=? order by id", first["trial_id"])]
    assert events == ["leased", "lease-expired", "requeued", "leased"]


def test_heartbeat_after_the_deadline_is_refused(api):
    token, _, lease = leased_pair(api)
    api.clock.advance(31)
    response = api.heartbeat(token, lease["lease_id"])
    assert response.status_code == 409
    assert "expired" in response.json()["detail"]


def test_trial_that_uses_up_its_attempts_is_failed_and_a_fresh_copy_is_queued(api):
    token = api.register_robot("r1")
    api.create_run(ga={"population_size": 2, "generations": 2}, max_requeues=1)
    first = api.lease_ok(token)
    assert api.failure(token, first["lease_id"], "robot fell over").status_code == 200
    again = api.lease_ok(token)
    assert (again["trial_id"], again["attempt"]) == (first["trial_id"], 2)
    ack = api.failure(token, again["lease_id"], "robot fell over again").json()
    assert ack["trial_state"] == "failed"  # max_trial_attempts is 2 in the test settings
    events = [e for (e,) in api.sql("select event from trial_events where trial_id=? order by id", first["trial_id"])]
    assert events[-2:] == ["trial-failed", "requeued-fresh-copy"]
    (copy_id,) = api.sql("select id from trials where replaces_trial_id=?", first["trial_id"])[0]
    assert api.sql("select individual_id from trials where id=?", copy_id) == api.sql(
        "select individual_id from trials where id=?", first["trial_id"]
    )


def test_give_up_policy_records_the_individual_and_the_run_moves_on(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 2, "generations": 2}, on_trial_failed="give_up", max_trial_attempts=1)
    doomed = api.lease_ok(token)
    api.failure(token, doomed["lease_id"], "cable pulled")
    fine = api.lease_ok(token)
    api.result(token, fine["lease_id"], 100.0)
    assert api.sql("select status from individuals where generation=0 order by index_in_generation") in (
        [("given_up",), ("evaluated",)],
        [("evaluated",), ("given_up",)],
    )
    assert api.run(run["id"])["generation"] == 1  # bred from the one evaluated parent
    assert api.sql("select count(*) from trial_events where event='individual-given-up'") == [(1,)]


# ---- results ---------------------------------------------------------------------------


def test_same_result_posted_twice_returns_the_same_answer_and_is_stored_once(api):
    token, _, lease = leased_pair(api)
    first = api.result(token, lease["lease_id"], 321.0, {"battery_mv": 8000})
    before = api.snapshot()
    second = api.result(token, lease["lease_id"], 321.0, {"battery_mv": 8000})
    assert first.status_code == second.status_code == 200
    assert first.json() == second.json()
    assert api.snapshot() == before
    assert api.sql("select count(*) from trial_events where event='result'") == [(1,)]


def test_a_different_result_on_a_completed_lease_conflicts_and_the_first_stands(api):
    token, _, lease = leased_pair(api)
    api.result(token, lease["lease_id"], 321.0)
    before = api.snapshot()
    response = api.result(token, lease["lease_id"], 999.0)
    assert response.status_code == 409
    assert api.snapshot() == before


def test_stale_lease_result_is_rejected_and_changes_nothing(api):
    slow, _, stale = leased_pair(api)
    fast = api.register_robot("r2")
    api.clock.advance(31)
    fresh = api.lease_ok(fast)
    assert fresh["trial_id"] == stale["trial_id"]
    before = api.snapshot()
    response = api.result(slow, stale["lease_id"], 400.0)
    assert response.status_code == 409
    assert "stale" in response.json()["detail"]
    assert api.snapshot() == before
    assert api.result(fast, fresh["lease_id"], 410.0).status_code == 200


def test_late_result_is_accepted_when_nobody_took_the_trial_over(api):
    token, _, lease = leased_pair(api)
    api.clock.advance(31)
    assert api.reap() == 1
    assert api.sql("select state from trials where id=?", lease["trial_id"]) == [("queued",)]
    response = api.result(token, lease["lease_id"], 250.0)
    assert response.status_code == 200
    assert response.json()["late"] is True
    assert api.sql("select state, fitness from trials where id=?", lease["trial_id"]) == [("done", 250.0)]


@pytest.mark.parametrize(
    "body, fragment",
    [
        ('{"fitness": NaN}', "finite"),
        ('{"fitness": Infinity}', "finite"),
        ('{"fitness": -Infinity}', "finite"),
        ('{"fitness": "lots"}', "valid number"),
        ('{"fitness": 12, "extra": 1}', "extra: unknown field; the fields here are: battery_start_v, battery_end_v, fitness, raw"),
        ('{"fitness": 12, "raw": {"v": NaN}}', "NaN"),
        ('{"raw": {}}', "Field required"),
        ("not json", "JSON"),
    ],
)
def test_malformed_result_gets_422_and_changes_nothing(api, body, fragment):
    token, _, lease = leased_pair(api)
    before = api.snapshot()
    response = api.client.post(
        f"/api/v1/leases/{lease['lease_id']}/result",
        content=body,
        headers={**api.bearer(token), "Content-Type": "application/json"},
    )
    assert response.status_code == 422
    assert fragment.lower() in response.text.lower()
    assert api.snapshot() == before


@pytest.mark.parametrize("fitness", [1500.5, -1500.5, 1e9])
def test_fitness_outside_the_kinds_range_gets_422_and_changes_nothing(api, fitness):
    token, _, lease = leased_pair(api)
    before = api.snapshot()
    response = api.result(token, lease["lease_id"], fitness)
    assert response.status_code == 422
    assert "outside the range" in response.json()["detail"]
    assert api.snapshot() == before


def test_result_for_an_unknown_lease_gets_404_and_changes_nothing(api):
    token, _, _ = leased_pair(api)
    before = api.snapshot()
    assert api.result(token, 9999, 1.0).status_code == 404
    assert api.snapshot() == before


# ---- tokens ----------------------------------------------------------------------------


def test_missing_or_wrong_tokens_get_401(api):
    assert api.client.post("/api/v1/runs", json={}).status_code == 401
    assert api.client.post("/api/v1/runs", json={}, headers=api.bearer("evo_nope")).status_code == 401
    assert api.client.post("/api/v1/leases").status_code == 401
    response = api.client.post("/api/v1/leases", headers=api.bearer("evr_nope"))
    assert response.status_code == 401 and response.headers["www-authenticate"] == "Bearer"
    assert api.client.get("/api/v1/runs").status_code == 401


def test_robot_tokens_cannot_use_operator_endpoints_and_vice_versa(api):
    token = api.register_robot("r1")
    before = api.snapshot()
    assert api.client.post("/api/v1/runs", json={}, headers=api.bearer(token)).status_code == 403
    assert api.client.post("/api/v1/robots", json={"name": "x", "kind": "rcx-wallfollower"}, headers=api.bearer(token)).status_code == 403
    assert api.client.post("/api/v1/leases", headers=api.operator).status_code == 403
    assert api.snapshot() == before


def test_a_robot_cannot_touch_another_robots_lease(api):
    owner, _, lease = leased_pair(api)
    intruder = api.register_robot("r2")
    before = api.snapshot()
    assert api.heartbeat(intruder, lease["lease_id"]).status_code == 403
    assert api.result(intruder, lease["lease_id"], 10.0).status_code == 403
    assert api.failure(intruder, lease["lease_id"], "sabotage").status_code == 403
    assert api.snapshot() == before


def test_tokens_are_stored_hashed(api):
    token = api.register_robot("r1")
    dump = repr(api.snapshot())
    assert token not in dump
    import hashlib

    assert api.sql("select token_hash from robots") == [(hashlib.sha256(token.encode()).hexdigest(),)]


def test_a_robot_only_gets_trials_of_its_own_kind(api, monkeypatch):
    token = api.register_robot("r1")
    api.create_run()
    # No second kind exists yet; a robot row with a foreign kind stands in for one.
    api.sql("update robots set kind='other-kind'")
    assert api.lease(token).status_code == 204


# ---- run control -----------------------------------------------------------------------


def test_paused_run_leases_nothing_until_resumed(api):
    token = api.register_robot("r1")
    run = api.create_run()
    assert api.client.post(f"/api/v1/runs/{run['id']}/pause", headers=api.operator).json()["state"] == "paused"
    assert api.lease(token).status_code == 204
    api.client.post(f"/api/v1/runs/{run['id']}/resume", headers=api.operator)
    assert api.lease(token).status_code == 200


def test_cancelled_run_drops_queued_trials_and_tells_running_robots_to_abort(api):
    token, run, lease = leased_pair(api)
    response = api.client.post(f"/api/v1/runs/{run['id']}/cancel", headers=api.operator)
    assert response.json()["state"] == "cancelled"
    assert api.heartbeat(token, lease["lease_id"]).json()["abort"] is True
    assert api.lease(api.register_robot("r2")).status_code == 204  # nothing left to lease
    assert api.client.post(f"/api/v1/runs/{run['id']}/resume", headers=api.operator).status_code == 409
    counts = api.run(run["id"])["trials"]
    assert counts["cancelled"] == 3 and counts["leased"] == 1


def test_a_result_posted_while_the_run_is_paused_counts_and_can_end_the_run(api):
    token = api.register_robot("r1")
    run = api.create_run(ga={"population_size": 2, "generations": 1})
    first = api.lease_ok(token)
    api.result(token, first["lease_id"], 10.0)
    last = api.lease_ok(token)
    api.client.post(f"/api/v1/runs/{run['id']}/pause", headers=api.operator)
    response = api.result(token, last["lease_id"], 20.0)
    assert response.status_code == 200, response.text
    assert api.run(run["id"])["state"] == "completed"


def test_leases_in_flight_get_a_fresh_period_after_a_server_restart(settings, clock, tmp_path):
    from fastapi.testclient import TestClient

    from conftest import Api
    from server.app import create_app

    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, tmp_path / "evohil.db", clock)
        token = api.register_robot("r1")
        api.create_run()
        lease = api.lease_ok(token)
    clock.advance(settings.lease_seconds + 5)  # the server was down longer than a lease
    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, tmp_path / "evohil.db", clock)
        assert api.reap() == 0
        assert api.heartbeat(token, lease["lease_id"]).status_code == 200


def test_a_late_result_after_the_last_attempt_expired_is_stale_once_its_fresh_copy_is_leased(api):
    slow = api.register_robot("r1")
    fast = api.register_robot("r2")
    api.create_run(ga={"population_size": 2, "generations": 2}, max_trial_attempts=1)
    late = api.lease_ok(slow)
    api.clock.advance(31)
    other = api.lease_ok(fast)  # leasing reaps (the trial fails, a fresh copy is queued behind the other individual's trial)
    assert api.result(fast, other["lease_id"], 1.0).status_code == 200  # a robot holds one trial at a time
    copy = api.lease_ok(fast)
    assert api.sql("select replaces_trial_id from trials where id = ?", copy["trial_id"]) == [(late["trial_id"],)]
    before = api.snapshot()
    response = api.result(slow, late["lease_id"], 400.0)
    assert response.status_code == 409 and "fresh copy" in response.json()["detail"]
    assert api.snapshot() == before


def test_a_late_result_on_the_last_fresh_copy_counts_when_nobody_took_it_since(api):
    token = api.register_robot("r1")
    api.create_run(ga={"population_size": 2, "generations": 3}, max_trial_attempts=1, max_requeues=1)
    first = api.lease_ok(token)
    api.clock.advance(31)
    api.reap()  # the first trial fails; a fresh copy is queued
    other = api.lease_ok(token)  # the other individual's trial comes first
    assert api.result(token, other["lease_id"], 1.0).status_code == 200
    copy = api.lease_ok(token)
    assert api.sql("select replaces_trial_id from trials where id = ?", copy["trial_id"]) == [(first["trial_id"],)]
    api.clock.advance(31)
    api.reap()  # the copy fails too: no requeue left, the individual is given up
    response = api.result(token, copy["lease_id"], 5.0)
    assert response.status_code == 200 and response.json()["late"] is True
    assert api.sql("select state, fitness from trials where id = ?", copy["trial_id"]) == [("done", 5.0)]
