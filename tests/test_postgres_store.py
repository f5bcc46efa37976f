"""PostgreSQL as a store: migrations, several server processes starting on one database, /healthz.

The queue's rules run on both stores in test_queue_rules.py (claims under
FOR UPDATE SKIP LOCKED there); this module covers what only PostgreSQL has.
"""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine

from conftest import OPERATOR_TOKEN, POSTGRES_SERVER
from evohil.demo import free_port
from server.app import create_app
from server.settings import Settings


def test_the_migrations_build_exactly_the_models_schema_on_postgresql(postgres_database):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from server.store.migrate import upgrade
    from server.store.models import Base

    upgrade(postgres_database)
    upgrade(postgres_database)  # a second time finds nothing to do
    engine = create_engine(postgres_database)
    try:
        with engine.connect() as connection:
            assert compare_metadata(MigrationContext.configure(connection), Base.metadata) == []
            assert connection.exec_driver_sql("select version_num from alembic_version").scalar() == "0015"
    finally:
        engine.dispose()


@pytest.mark.parametrize("store", ["sqlite", "postgresql"], indirect=True)
def test_healthz_names_the_store_and_that_it_is_reachable(api, store):
    body = api.client.get("/healthz").json()
    assert body["status"] == "ok" and body["store"] == store and body["store_reachable"] is True


def test_healthz_says_503_when_the_store_cannot_be_reached(tmp_path):
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'gone.db'}", operator_token=OPERATOR_TOKEN, reap_interval_seconds=3600.0)
    with TestClient(create_app(settings)) as client:
        client.app.state.db.read_engine = create_engine("sqlite:////nonexistent/dir/x.db")  # a store that has gone away
        response = client.get("/healthz")
        assert response.status_code == 503 and response.json()["store_reachable"] is False


@pytest.mark.e2e
def test_two_server_processes_start_together_on_a_fresh_postgresql_database(postgres_database, tmp_path):
    """Both migrate at once (one waits on the advisory lock), both serve, and a run made on one is leased on the other."""
    name = f"evohil_twins_{uuid.uuid4().hex[:8]}"
    admin = create_engine(f"{POSTGRES_SERVER}/postgres", isolation_level="AUTOCOMMIT")
    with admin.connect() as con:
        con.exec_driver_sql(f'CREATE DATABASE "{name}"')
    url = f"{POSTGRES_SERVER}/{name}"
    env = {"EVOHIL_OPERATOR_TOKEN": OPERATOR_TOKEN, "EVOHIL_DATABASE_URL": url, "PATH": "/usr/bin:/bin"}
    ports = [free_port(), free_port()]
    servers = [
        subprocess.Popen([sys.executable, "-m", "evohil", "server", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                         env=env, stdout=open(tmp_path / f"server-{port}.log", "w"), stderr=subprocess.STDOUT)
        for port in ports
    ]
    try:
        deadline = time.monotonic() + 60
        bodies = {}
        while len(bodies) < 2 and time.monotonic() < deadline:
            for port in ports:
                try:
                    bodies[port] = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).json()
                except httpx.HTTPError:
                    pass
            assert all(s.poll() is None for s in servers), [open(tmp_path / f"server-{p}.log").read() for p in ports]
            time.sleep(0.2)
        assert len(bodies) == 2 and all(b["store"] == "postgresql" and b["store_reachable"] for b in bodies.values())
        operator = {"Authorization": f"Bearer {OPERATOR_TOKEN}"}
        first, second = (f"http://127.0.0.1:{port}" for port in ports)
        token = httpx.post(f"{first}/api/v1/robots", json={"name": "r1", "kind": "rcx-wallfollower"}, headers=operator).json()["token"]
        created = httpx.post(f"{first}/api/v1/runs", json={"ga": {"population_size": 4, "generations": 1}, "noise": "off"}, headers=operator)
        assert created.status_code == 201, created.text
        lease = httpx.post(f"{second}/api/v1/leases", headers={"Authorization": f"Bearer {token}"})
        assert lease.status_code == 200 and isinstance(lease.json()["genome"], str)
    finally:
        for server in servers:
            server.terminate()
        for server in servers:
            server.wait(timeout=30)
        with admin.connect() as con:
            con.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()


def test_a_server_restarting_beside_another_extends_only_its_own_leases_and_alone_it_extends_all(postgres_database):
    """With another server connected, only the robots this server was serving could not heartbeat while it was down."""
    import datetime as dt

    from conftest import _empty_postgres
    from server.schemas import parse_run_config
    from server.service import expiry, queue
    from server.service.robots import mark_robot_seen, register_robot
    from server.service.runs import create_run
    from server.store.db import Database
    from server.store.migrate import upgrade
    from server.store.models import Lease

    _empty_postgres(postgres_database)
    upgrade(postgres_database)
    running, restarting = Database(postgres_database, server_name="test-a"), Database(postgres_database, server_name="test-b")
    t0 = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.timezone.utc)
    policy = queue.QueuePolicy(lease_seconds=30)
    try:
        with running.write() as s:
            create_run(s, parse_run_config({"ga": {"population_size": 3, "generations": 1}, "noise": "off"}), default_max_attempts=3)
            robots = [register_robot(s, f"r{i}", "rcx-wallfollower")[0].id for i in range(3)]
        # r0 leased through the server that will restart, r1 through the one that stays up;
        # r2 leased through the restarting one, then moved over and heartbeated through the other.
        with restarting.write() as s:
            own = queue.lease_next_trial(s, mark_robot_seen(s, robots[0], t0), policy, t0, served_by=restarting.server_name)
        with running.write() as s:
            other = queue.lease_next_trial(s, mark_robot_seen(s, robots[1], t0), policy, t0, served_by=running.server_name)
        with restarting.write() as s:
            moved = queue.lease_next_trial(s, mark_robot_seen(s, robots[2], t0), policy, t0, served_by=restarting.server_name)
        with running.write() as s:
            queue.heartbeat(s, mark_robot_seen(s, robots[2], t0), moved.lease_id, None, policy, t0, served_by=running.server_name)
        restarting.dispose()  # killed; its connections are gone
        later = t0 + dt.timedelta(seconds=100)  # every lease is silent past its deadline now
        with restarting.write() as s:
            assert expiry.other_servers_connected(s, restarting.server_name) >= 1
            assert expiry.grant_restart_grace(s, later, 30, server_name=restarting.server_name) == 1
        with restarting.read() as s:
            deadlines = {name: s.get(Lease, leased.lease_id).deadline for name, leased in (("own", own), ("other", other), ("moved", moved))}
        assert deadlines == {"own": later + dt.timedelta(seconds=30), "other": other.deadline, "moved": t0 + dt.timedelta(seconds=30)}
        running.dispose()  # the other server is gone too: now this start could have interrupted every lease
        # A closed connection's backend leaves pg_stat_activity a moment later (CI once still saw it): wait for that.
        import time

        deadline = time.monotonic() + 10
        while True:
            with restarting.read() as s:
                left = expiry.other_servers_connected(s, restarting.server_name)
            if left == 0 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert left == 0
        with restarting.write() as s:
            assert expiry.grant_restart_grace(s, later, 30, server_name=restarting.server_name) == 2
        with restarting.read() as s:
            assert {s.get(Lease, leased.lease_id).deadline for leased in (own, other, moved)} == {later + dt.timedelta(seconds=30)}
    finally:
        running.dispose()
        restarting.dispose()


def test_an_expiry_that_lost_the_race_to_a_result_through_another_server_changes_nothing(postgres_database):
    """The reaper found a lease silent; before it locked the run, a result came in through another server.

    The reaper reads the lease again under the run's lock and leaves it be:
    the result stands, the trial is not requeued, no expiry is recorded.
    """
    import datetime as dt

    from conftest import _empty_postgres
    from server.schemas import TrialResult, parse_run_config
    from server.service import expiry, queue, results
    from server.service.robots import mark_robot_seen, register_robot
    from server.service.runs import create_run
    from server.store.db import Database
    from server.store.migrate import upgrade
    from server.store.models import Lease, Trial, TrialEvent
    from sqlalchemy import select

    _empty_postgres(postgres_database)
    upgrade(postgres_database)
    reaper_server, result_server = Database(postgres_database), Database(postgres_database)
    t0 = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.timezone.utc)
    past_deadline = t0 + dt.timedelta(seconds=31)
    try:
        with result_server.write() as s:
            create_run(s, parse_run_config({"ga": {"population_size": 2, "generations": 1}, "noise": "off"}), default_max_attempts=3)
            robot_id = register_robot(s, "r1", "rcx-wallfollower")[0].id
            leased = queue.lease_next_trial(s, mark_robot_seen(s, robot_id, t0), queue.QueuePolicy(lease_seconds=30), t0)
        with reaper_server.write() as reaping:
            (silent,) = reaping.scalars(select(Lease).where(Lease.state == "active", Lease.deadline < past_deadline)).all()
            with result_server.write() as s:  # committed while the reaper holds its stale row
                results.record_result(s, mark_robot_seen(s, robot_id, past_deadline), leased.lease_id, TrialResult(fitness=5.0), past_deadline)
            assert expiry.expire_lease(reaping, silent, past_deadline) is False
        with reaper_server.read() as s:
            lease, trial = s.get(Lease, leased.lease_id), s.get(Trial, leased.trial_id)
            events = s.scalars(select(TrialEvent.event).where(TrialEvent.trial_id == leased.trial_id).order_by(TrialEvent.id)).all()
        assert (lease.state.value, trial.state.value, trial.fitness) == ("completed", "done", 5.0)
        assert events == ["leased", "result"]
    finally:
        reaper_server.dispose()
        result_server.dispose()


def _two_servers(postgres_database):
    from conftest import _empty_postgres
    from server.store.db import Database
    from server.store.migrate import upgrade

    _empty_postgres(postgres_database)
    upgrade(postgres_database)
    return Database(postgres_database, server_name="test-a"), Database(postgres_database, server_name="test-b")


def _wait_until_a_lock_is_awaited(database, timeout: float = 10.0) -> None:
    """Until some other transaction on the database waits for a row lock (pg_stat_activity)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with database.read() as s:
            if s.connection().exec_driver_sql(
                "select count(*) from pg_stat_activity where datname = current_database() and wait_event_type = 'Lock'"
            ).scalar():
                return
        time.sleep(0.02)
    raise AssertionError("nobody started waiting for a lock")


def test_a_late_result_waiting_for_an_expiry_on_another_server_sees_what_the_expiry_did(postgres_database):
    """The expiry used up the trial's last attempt and queued a fresh copy; a result came in for the expired lease meanwhile.

    The result waits for the run's lock, then reads the lease and trial as the
    expiry left them: the late result counts and the fresh copy is cancelled
    (read before the lock, the lease would look active and the copy be
    measured too).
    """
    import datetime as dt
    import threading

    from server.schemas import TrialResult, parse_run_config
    from server.service import expiry, queue, results
    from server.service.robots import mark_robot_seen, register_robot
    from server.service.runs import create_run
    from server.store.models import Lease, Trial
    from sqlalchemy import select

    reaper_server, result_server = _two_servers(postgres_database)
    t0 = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.timezone.utc)
    try:
        with reaper_server.write() as s:
            create_run(s, parse_run_config({"ga": {"population_size": 2, "generations": 1}, "noise": "off"}), default_max_attempts=1)
            robot_id = register_robot(s, "r1", "rcx-wallfollower")[0].id
            leased = queue.lease_next_trial(s, mark_robot_seen(s, robot_id, t0), queue.QueuePolicy(lease_seconds=30), t0)
        late = t0 + dt.timedelta(seconds=40)
        outcome = {}

        def post_result() -> None:
            with result_server.write() as s:
                outcome["late"] = results.record_result(s, mark_robot_seen(s, robot_id, late), leased.lease_id, TrialResult(fitness=5.0), late).late

        with reaper_server.write() as reaping:
            assert expiry.reap_expired_leases(reaping, late) == 1  # last attempt: the trial fails, a fresh copy is queued
            posting = threading.Thread(target=post_result)
            posting.start()
            _wait_until_a_lock_is_awaited(reaper_server)
        posting.join(timeout=30)
        assert outcome == {"late": True}
        with reaper_server.read() as s:
            trials = [(t.id, t.state.value) for t in s.scalars(select(Trial).where(Trial.individual_id == s.get(Trial, leased.trial_id).individual_id).order_by(Trial.id))]
            lease = s.get(Lease, leased.lease_id)
        assert trials[0] == (leased.trial_id, "done") and [state for _, state in trials[1:]] == ["cancelled"]
        assert lease.state.value == "completed"
    finally:
        reaper_server.dispose()
        result_server.dispose()


def test_a_claim_does_not_wait_for_a_run_another_server_has_locked(postgres_database):
    """A claim only references its run (its event's foreign key); the run's lock must not make it wait.

    It used to: the claim held a queued trial and waited for the run, while
    the lock's holder, ending the run, waited for that trial: a deadlock
    that cost one of them a 500.
    """
    import datetime as dt
    import threading

    from server.schemas import parse_run_config
    from server.service import queue, run_rows
    from server.service.robots import mark_robot_seen, register_robot
    from server.service.runs import create_run
    from server.store.models import Trial
    from server.store.states import RunState
    from sqlalchemy import select

    holder_server, claim_server = _two_servers(postgres_database)
    t0 = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.timezone.utc)
    try:
        with holder_server.write() as s:
            run_id = create_run(s, parse_run_config({"ga": {"population_size": 4, "generations": 1}, "noise": "off"}), default_max_attempts=3).id
            robot_id = register_robot(s, "r1", "rcx-wallfollower")[0].id
        claimed = {}

        def claim() -> None:
            with claim_server.write() as s:
                claimed["trial_id"] = queue.lease_next_trial(s, mark_robot_seen(s, robot_id, t0), queue.QueuePolicy(lease_seconds=30), t0).trial_id

        with holder_server.write() as s:
            run = run_rows.get_run(s, run_id, for_update=True)  # as a result, an expiry or a cancel does first
            claiming = threading.Thread(target=claim)
            claiming.start()
            claiming.join(timeout=10)
            assert not claiming.is_alive(), "the claim waited for the run's lock"
            run_rows.finish_run(s, run, RunState.CANCELLED, "cancelled by the operator")
        with holder_server.read() as s:
            states = dict(s.execute(select(Trial.id, Trial.state).where(Trial.run_id == run_id)).all())
        assert states.pop(claimed["trial_id"]).value == "leased"  # leased before the cancel: its robot is told to abort at its next heartbeat
        assert {state.value for state in states.values()} == {"cancelled"}
    finally:
        holder_server.dispose()
        claim_server.dispose()


def test_restart_grace_leaves_alone_a_lease_another_servers_reaper_is_expiring(postgres_database):
    import datetime as dt

    from server.schemas import parse_run_config
    from server.service import expiry, queue
    from server.service.robots import mark_robot_seen, register_robot
    from server.service.runs import create_run
    from server.store.models import Lease, Trial

    restarting, reaper_server = _two_servers(postgres_database)
    t0 = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.timezone.utc)
    try:
        with restarting.write() as s:
            create_run(s, parse_run_config({"ga": {"population_size": 2, "generations": 1}, "noise": "off"}), default_max_attempts=3)
            robot_id = register_robot(s, "r1", "rcx-wallfollower")[0].id
            leased = queue.lease_next_trial(s, mark_robot_seen(s, robot_id, t0), queue.QueuePolicy(lease_seconds=30), t0, served_by=restarting.server_name)
        later = t0 + dt.timedelta(seconds=100)
        with reaper_server.write() as reaping:
            assert expiry.reap_expired_leases(reaping, later) == 1  # not committed yet: the lease's row is locked
            with restarting.write() as s:  # does not wait for the reaper, and extends nothing under it
                assert expiry.grant_restart_grace(s, later, 30, server_name=restarting.server_name) == 0
        with restarting.read() as s:
            lease, trial = s.get(Lease, leased.lease_id), s.get(Trial, leased.trial_id)
        assert (lease.state.value, lease.deadline, lease.ended_at) == ("expired", leased.deadline, later)
        assert (trial.state.value, trial.lease_deadline) == ("queued", None)
    finally:
        restarting.dispose()
        reaper_server.dispose()


def test_a_read_sees_one_snapshot_while_results_commit_beside_it(postgres_database):
    """A view built from several queries must not see a result in one and not in the next (it answered a 500 on PostgreSQL)."""
    from sqlalchemy import text

    reader, writer = _two_servers(postgres_database)
    try:
        with writer.write() as s:
            s.execute(text("insert into robots (name, kind, token_hash, created_at) values ('r1', 'rcx-wallfollower', 'h1', now())"))
        with reader.read() as s:
            first = s.execute(text("select count(*) from robots")).scalar()
            with writer.write() as w:  # committed between the read's two queries
                w.execute(text("insert into robots (name, kind, token_hash, created_at) values ('r2', 'rcx-wallfollower', 'h2', now())"))
            second = s.execute(text("select count(*) from robots")).scalar()
        with reader.read() as s:
            after = s.execute(text("select count(*) from robots")).scalar()
        assert (first, second, after) == (1, 1, 2)
        # The same pool's connections go back to the default for writes (READ COMMITTED, with the row locks doing the rest).
        with reader.write() as s:
            assert s.execute(text("show transaction_isolation")).scalar() == "read committed"
    finally:
        reader.dispose()
        writer.dispose()
