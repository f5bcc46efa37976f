"""The robot endpoints' lean path (issue 11): one token look-up per request, Core SQL, a heartbeat's commit without fsync.

The queue's rules themselves are pinned in tests/test_queue_rules.py; here,
what the lean path changed: who is authenticated where, what a refused
request leaves behind, and how durable each commit is.  Every test runs on
SQLite and on PostgreSQL.
"""

from __future__ import annotations

import datetime as dt

import httpx
import pytest
from conftest import STORES
from processes import OPERATOR_TOKEN, ServerProcess

from server.store.db import Database
from server.store.migrate import upgrade

pytestmark = pytest.mark.parametrize("store", STORES, indirect=True)


def _robot_seen(api, name: str):
    (seen,) = api.sql("select last_seen_at from robots where name = ?", name)[0]
    return seen


def test_every_robot_request_marks_the_robot_seen_and_a_refused_one_does_not(api):
    token = api.register_robot("r1")
    api.create_run()
    assert _robot_seen(api, "r1") is None
    lease = api.lease_ok(token)
    first_seen = _robot_seen(api, "r1")
    assert first_seen is not None
    api.clock.advance(5)
    assert api.heartbeat(token, lease["lease_id"]).status_code == 200
    after_heartbeat = _robot_seen(api, "r1")
    assert after_heartbeat != first_seen
    api.clock.advance(5)
    before = api.snapshot()
    # A refused request is rolled back whole, "seen" included.
    assert api.heartbeat(token, 9999).status_code == 404
    assert api.result(token, lease["lease_id"], 1e9).status_code == 422  # outside the kind's range: refused after the look-up
    assert api.snapshot() == before
    assert api.result(token, lease["lease_id"], 3.0).status_code == 200
    assert _robot_seen(api, "r1") != after_heartbeat


def test_a_token_nobody_holds_gets_401_from_every_robot_endpoint_and_changes_nothing(api):
    token = api.register_robot("r1")
    api.create_run()
    lease = api.lease_ok(token)
    before = api.snapshot()
    stranger = "evr_" + "x" * 43
    for response in (
        api.lease(stranger),
        api.heartbeat(stranger, lease["lease_id"]),
        api.result(stranger, lease["lease_id"], 1.0),
        api.failure(stranger, lease["lease_id"], "no"),
    ):
        assert response.status_code == 401, response.text
        assert response.json()["detail"] == "invalid token"
        assert response.headers["www-authenticate"] == "Bearer"
    assert api.snapshot() == before


def test_a_heartbeat_on_a_lease_that_ended_explains_why_and_changes_nothing(api):
    token = api.register_robot("r1")
    api.create_run()
    lease = api.lease_ok(token)
    assert api.result(token, lease["lease_id"], 2.0).status_code == 200
    before = api.snapshot()
    response = api.heartbeat(token, lease["lease_id"])
    assert response.status_code == 409
    assert response.json()["detail"] == f"lease {lease['lease_id']} is completed; it can no longer be extended"
    assert api.snapshot() == before


def test_a_heartbeat_commits_without_waiting_for_the_disk_and_the_next_write_waits_again(database_url):
    upgrade(database_url)
    db = Database(database_url)
    durability = "PRAGMA synchronous" if db.is_sqlite else "SHOW synchronous_commit"
    try:
        with db.write(durable=False) as session:
            relaxed = session.connection().exec_driver_sql(durability).scalar()
        # The same pooled connection serves the next write: it must be durable again.
        levels = []
        for _ in range(3):
            with db.write() as session:
                levels.append(session.connection().exec_driver_sql(durability).scalar())
        with db.read() as session:
            levels.append(session.connection().exec_driver_sql(durability).scalar())
    finally:
        db.dispose()
    if db.is_sqlite:
        assert relaxed == 1  # NORMAL: in WAL mode, no fsync at commit
        assert levels == [2, 2, 2, 2]  # FULL
    else:
        assert relaxed == "off"
        assert levels == ["on", "on", "on", "on"]


@pytest.mark.e2e
def test_a_heartbeat_survives_the_server_being_killed_right_after_it(tmp_path, database_url):
    """Not fsynced is not lost: a SIGKILLed server process takes no acknowledged heartbeat with it.

    What ``Database.write(durable=False)`` promises: on SQLite (WAL with
    ``synchronous=NORMAL``) a crash of the process loses no commit, only a
    power cut or an OS crash can.  On PostgreSQL the kill leaves the database
    server running, so there this only checks that the acknowledged deadline
    is the stored one.
    """
    server = ServerProcess(tmp_path, database_url)
    server.start()
    try:
        operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
        with httpx.Client(base_url=server.url, timeout=30) as http:
            token = http.post("/api/v1/robots", json={"name": "r1", "kind": "rcx-wallfollower"}, headers=operator).json()["token"]
            http.post("/api/v1/runs", json={"ga": {"population_size": 2, "generations": 1}, "noise": "off"}, headers=operator).raise_for_status()
            robot = {"Authorization": f"Bearer {token}"}
            lease = http.post("/api/v1/leases", headers=robot).json()
            ack = http.post(f"/api/v1/leases/{lease['lease_id']}/heartbeat", json={"progress": {"elapsed_s": 4}}, headers=robot).json()
        server.kill()
    finally:
        server.stop()
    db = Database(server.database_url)
    try:
        with db.read() as session:
            deadline, progress = session.connection().exec_driver_sql(
                f"select deadline, progress from leases where id = {int(lease['lease_id'])}"
            ).one()
    finally:
        db.dispose()
    acknowledged = dt.datetime.fromisoformat(ack["lease_deadline"])
    stored = deadline if isinstance(deadline, dt.datetime) else dt.datetime.fromisoformat(deadline)
    stored = stored if stored.tzinfo else stored.replace(tzinfo=dt.timezone.utc)  # SQLite keeps no zone
    assert stored == acknowledged
    assert acknowledged > dt.datetime.fromisoformat(lease["lease_deadline"])
    assert "elapsed_s" in str(progress)


def test_a_bad_token_is_refused_before_a_bad_body_is_and_changes_nothing(api):
    token = api.register_robot("r1")
    api.create_run()
    lease = api.lease_ok(token)
    before = api.snapshot()
    bad_heartbeat = {"progress": "not an object"}
    url = f"/api/v1/leases/{lease['lease_id']}/heartbeat"
    refusals = {
        "nobody's token": (api.bearer("evr_" + "y" * 43), 401, "invalid token"),
        "no token": ({}, 401, "missing bearer token (Authorization: Bearer <token>)"),
        "the operator's token": (api.operator, 403, "the operator token cannot act as a robot; register a robot and use its token"),
    }
    for why, (headers, status, detail) in refusals.items():
        for response in (
            api.client.post(url, json=bad_heartbeat, headers=headers),
            api.client.post(f"/api/v1/leases/{lease['lease_id']}/result", json={"fitness": "fast"}, headers=headers),
            api.client.post("/api/v1/leases/0/failure", json={"reason": "x"}, headers=headers),  # a path id out of range
        ):
            assert (response.status_code, response.json()["detail"]) == (status, detail), why
    # The robot's own token with the same bad body: the body's 422, with where it is wrong.
    response = api.client.post(url, json=bad_heartbeat, headers=api.bearer(token))
    assert response.status_code == 422 and response.json()["errors"][0]["loc"] == ["body", "progress"]
    assert api.snapshot() == before


def test_a_lease_remembers_the_server_that_granted_it_and_then_the_one_that_took_its_heartbeat(settings, clock, store, tmp_path):
    from fastapi.testclient import TestClient

    from conftest import Api
    from server.app import create_app

    location = tmp_path / "evohil.db" if store == "sqlite" else settings.database_url
    named = {name: settings.model_copy(update={"server_name": name}) for name in ("lab-a", "lab-b")}
    with TestClient(create_app(named["lab-a"], clock=clock)) as a, TestClient(create_app(named["lab-b"], clock=clock)) as b:
        via_a, via_b = Api(a, location, clock), Api(b, location, clock)
        token = via_a.register_robot("r1")
        via_a.create_run()
        lease = via_a.lease_ok(token)
        assert via_a.sql("select served_by from leases where id = ?", lease["lease_id"]) == [("lab-a",)]
        assert via_b.heartbeat(token, lease["lease_id"]).status_code == 200
        assert via_a.sql("select served_by from leases where id = ?", lease["lease_id"]) == [("lab-b",)]
    # Unnamed, a server is its host and port: the same across its restarts.
    import socket

    assert settings.effective_server_name() == f"{socket.gethostname()[:40]}-{settings.port}"


def test_only_the_heartbeat_commits_without_waiting_for_the_disk(api):
    from sqlalchemy import event

    relaxing = "PRAGMA synchronous=NORMAL" if api.store == "sqlite" else "SET LOCAL synchronous_commit TO OFF"
    statements: list[str] = []
    engine = api.client.app.state.db.write_engine
    listener = lambda _conn, _cursor, statement, *_rest: statements.append(statement)  # noqa: E731
    token = api.register_robot("r1")
    api.create_run()

    def relaxed_by(call):
        """What ``call`` returned, and whether its commit was relaxed."""
        statements.clear()
        outcome = call()
        return outcome, relaxing in statements

    event.listen(engine, "before_cursor_execute", listener)
    try:
        lease, relaxed_lease = relaxed_by(lambda: api.lease_ok(token))
        heartbeat, relaxed_heartbeat = relaxed_by(lambda: api.heartbeat(token, lease["lease_id"]))
        result, relaxed_result = relaxed_by(lambda: api.result(token, lease["lease_id"], 2.0))
    finally:
        event.remove(engine, "before_cursor_execute", listener)
    assert heartbeat.status_code == 200, heartbeat.text
    assert result.status_code == 200, result.text
    assert (relaxed_lease, relaxed_heartbeat, relaxed_result) == (False, True, False)
