"""A lease is delivered at most once and none is stranded (issue 29), on SQLite and on PostgreSQL.

A fault campaign saw a server killed after a lease was committed and before its
answer was sent: the daemon asked again, got a second trial, and the first
lease, never heartbeated, was extended by every restart's grace while its run
stalled for minutes.  Each rule below is one the campaign's reproduction broke.
"""

from __future__ import annotations

import pytest
import sqlalchemy.exc
from fastapi.testclient import TestClient

from conftest import STORES, Api
from server.app import create_app
from server.service.expiry import MAX_RESTART_GRACES
from server.service.results import MAX_ATTEMPTS_GIVEN_BACK
from server.store.models import Lease, utcnow
from server.store.states import LeaseState

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)

DAEMON = {"backend": "rcx", "simulated": False, "session": "lab-daemon-0001", "host": "lab-pc-1"}


def register(api: Api, name: str = "rcx-1") -> str:
    response = api.client.post("/api/v1/robots", json={"name": name, "kind": "rcx-wallfollower", "robot_class": "hardware"}, headers=api.operator)
    assert response.status_code == 201, response.text
    return response.json()["token"]


def lease(api: Api, token: str):
    return api.client.post("/api/v1/leases", json=DAEMON, headers=api.bearer(token))


def active_leases(api: Api, token_robot: str = "rcx-1") -> list[tuple]:
    return api.sql(
        "select l.id, l.trial_id, l.deadline from leases l join robots r on r.id = l.robot_id where r.name = ? and l.state = 'active'", token_robot
    )


def test_a_lease_whose_answer_was_lost_is_granted_again_not_a_second_trial(api):
    """The issue's reproduction: the same session asks twice; the first answer never arrived."""
    token = register(api)
    api.create_run(ga={"population_size": 2, "generations": 1})
    first = lease(api, token)
    assert first.status_code == 200  # ... and imagine this answer dropped on its way to the daemon
    api.clock.advance(5)
    again = lease(api, token)
    assert again.status_code == 200
    first, again = first.json(), again.json()
    assert (again["lease_id"], again["trial_id"], again["attempt"], again["genome"]) == (first["lease_id"], first["trial_id"], 1, first["genome"])
    assert again["lease_deadline"] > first["lease_deadline"], "the lease granted again starts a fresh period"
    assert len(active_leases(api)) == 1
    assert api.sql("select event from trial_events where lease_id = ? order by id", first["lease_id"]) == [("leased",), ("lease-granted-again",)]
    # The robot measures it and goes on to the other trial as usual.
    assert api.result(token, again["lease_id"], 100.0).status_code == 200
    second = lease(api, token).json()
    assert second["trial_id"] != first["trial_id"] and len(active_leases(api)) == 1


def test_a_lease_the_robot_started_and_left_is_failed_as_abandoned_when_it_asks_for_another(api):
    token = register(api)
    api.create_run(ga={"population_size": 2, "generations": 1})
    started = lease(api, token).json()
    assert api.heartbeat(token, started["lease_id"], {"elapsed_s": 3}).status_code == 200
    following = lease(api, token).json()
    assert following["lease_id"] != started["lease_id"]
    assert api.sql("select state, failure_reason from leases where id = ?", started["lease_id"]) == [
        ("failed", "abandoned: the robot's daemon asked for another trial while it held this one")
    ]
    assert api.sql("select event from trial_events where lease_id = ? order by id", started["lease_id"])[-1] == ("lease-abandoned",)
    assert [row[0] for row in active_leases(api)] == [following["lease_id"]]
    # The abandoned trial was queued again before the new grant, first in queue order: it comes back on its next attempt.
    assert (following["trial_id"], following["attempt"]) == (started["trial_id"], 2)


def test_the_database_refuses_a_second_active_lease_for_one_robot(api):
    token = register(api)
    api.create_run(ga={"population_size": 2, "generations": 1})
    held = lease(api, token).json()
    db = api.client.app.state.db
    with pytest.raises(sqlalchemy.exc.IntegrityError):
        with db.write() as session:
            robot_id = session.get(Lease, held["lease_id"]).robot_id
            session.add(Lease(trial_id=held["trial_id"] + 1, robot_id=robot_id, attempt=1, state=LeaseState.ACTIVE, deadline=utcnow()))
            session.flush()
    assert len(active_leases(api)) == 1


def test_restart_grace_is_bounded_for_a_lease_nobody_heartbeats(settings, clock, tmp_path, store):
    """The reproduction's second half: a server restarted every 10 s moved a silent lease's deadline on forever."""
    database = tmp_path / "evohil.db" if store == "sqlite" else settings.database_url
    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, database, clock)
        token = register(api)
        api.create_run(ga={"population_size": 2, "generations": 1})
        stranded = lease(api, token).json()  # its answer lost; the daemon never heard of it
        deadlines = api.sql("select deadline from leases where id = ?", stranded["lease_id"])[0]
    for _restart in range(MAX_RESTART_GRACES + 3):
        clock.advance(10)
        with TestClient(create_app(settings, clock=clock)) as client:
            deadlines += Api(client, database, clock).sql("select deadline from leases where id = ?", stranded["lease_id"])[0]
    moves = sum(later != earlier for earlier, later in zip(deadlines, deadlines[1:]))
    assert moves == MAX_RESTART_GRACES, f"the deadline should move at the first {MAX_RESTART_GRACES} restarts only: {deadlines}"
    # Once the bound is reached the lease lapses, its trial is queued again, and the run moves on.
    clock.advance(settings.lease_seconds + 1)
    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, database, clock)
        assert api.reap() == 1
        assert api.sql("select state from trials where id = ?", stranded["trial_id"]) == [("queued",)]


def test_a_heartbeat_earns_a_lease_its_restart_graces_again(settings, clock, tmp_path, store):
    database = tmp_path / "evohil.db" if store == "sqlite" else settings.database_url
    with TestClient(create_app(settings, clock=clock)) as client:
        api = Api(client, database, clock)
        token = register(api)
        api.create_run(ga={"population_size": 2, "generations": 1})
        measuring = lease(api, token).json()
    for _restart in range(3 * MAX_RESTART_GRACES):
        clock.advance(settings.lease_seconds + 5)  # each outage longer than a lease: only the grace keeps the trial
        with TestClient(create_app(settings, clock=clock)) as client:
            api = Api(client, database, clock)
            assert api.reap() == 0
            assert api.heartbeat(token, measuring["lease_id"]).status_code == 200, "a robot that heartbeats after each restart keeps its trial"


def test_a_failure_before_the_trial_started_does_not_use_up_an_attempt(api):
    token = register(api)
    api.create_run(ga={"population_size": 2, "generations": 1}, max_trial_attempts=1)
    granted = lease(api, token).json()
    response = api.client.post(
        f"/api/v1/leases/{granted['lease_id']}/failure", json={"reason": "link lost while downloading the parameters", "started": False}, headers=api.bearer(token)
    )
    assert response.status_code == 200, response.text
    assert response.json()["trial_state"] == "queued", "one attempt allowed, none used: the trial is queued again, not failed"
    assert api.sql("select attempt_counted from leases where id = ?", granted["lease_id"]) in ([(0,)], [(False,)])
    again = lease(api, token).json()
    assert (again["trial_id"], again["attempt"]) == (granted["trial_id"], 1)
    # A started trial's failure counts as before: the only attempt is used, the trial fails.
    assert api.failure(token, again["lease_id"], "wedged, motor stalled").json()["trial_state"] == "failed"


def test_a_robot_that_always_fails_before_starting_cannot_hold_a_trial_in_the_queue_forever(api):
    token = register(api)
    api.create_run(ga={"population_size": 2, "generations": 1}, max_trial_attempts=1)
    states = []
    for _ in range(MAX_ATTEMPTS_GIVEN_BACK + 1):
        granted = lease(api, token).json()
        answer = api.client.post(f"/api/v1/leases/{granted['lease_id']}/failure", json={"reason": "no link", "started": False}, headers=api.bearer(token))
        states.append((granted["trial_id"], answer.json()["trial_state"]))
    first_trial = states[0][0]
    assert states[:MAX_ATTEMPTS_GIVEN_BACK] == [(first_trial, "queued")] * MAX_ATTEMPTS_GIVEN_BACK
    assert states[-1] == (first_trial, "failed")


def test_started_must_be_a_boolean(api):
    token = register(api)
    api.create_run(ga={"population_size": 2, "generations": 1})
    granted = lease(api, token).json()
    before = api.snapshot()
    bad = api.client.post(f"/api/v1/leases/{granted['lease_id']}/failure", json={"reason": "x", "started": "no"}, headers=api.bearer(token))
    assert bad.status_code == 422 and bad.json()["errors"][0]["loc"] == ["body", "started"]
    assert api.snapshot() == before


def test_a_daemon_that_ends_its_session_hands_its_trial_back_and_resumes_it_after_a_restart(api):
    """The RCX crash in the issue: the daemon died mid-trial, ended its session in a finally, and its restart was refused (409)."""
    token = register(api)
    api.create_run(ga={"population_size": 2, "generations": 1})
    in_flight = lease(api, token).json()
    assert api.heartbeat(token, in_flight["lease_id"]).status_code == 200
    assert api.client.delete(f"/api/v1/sessions/{DAEMON['session']}", headers=api.bearer(token)).status_code == 204
    assert api.sql("select state from leases where id = ?", in_flight["lease_id"]) == [("expired",)]
    assert api.sql("select event from trial_events where lease_id = ? order by id", in_flight["lease_id"])[-1] == ("lease-handed-back",)
    restarted = api.client.post("/api/v1/sessions", json={**DAEMON, "starting": True}, headers=api.bearer(token))
    assert restarted.status_code == 200, restarted.text
    # A result the stopped daemon still had in its outbox counts, as any late result does, while nobody measured the trial since.
    assert api.result(token, in_flight["lease_id"], 321.0).status_code == 200
    assert api.sql("select state, fitness from trials where id = ?", in_flight["trial_id"]) == [("done", 321.0)]
