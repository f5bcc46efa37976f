"""Lease expiry: the reaper, the restart grace, and what an expired or failed lease does to its trial (server/service/queue.py has the rules)."""

from __future__ import annotations

import datetime as dt
import logging

from sqlalchemy import select, text, update
from sqlalchemy.orm import Session

from server.store.db import SERVER_NAME_PREFIX
from server.service import run_rows, telling
from server.store.models import Individual, Lease, Run, Trial
from server.store.states import IndividualPurpose, IndividualStatus, LeaseState, RunState, TrialState



log = logging.getLogger("evohil.queue")
_LEASES, _TRIALS = Lease.__table__, Trial.__table__

# ---- expiry ----------------------------------------------------------------------------


# Several server processes on one PostgreSQL database: one reaps at a time.
REAPER_ADVISORY_LOCK = 0x65766F_0001  # "evo" 1


def reap_expired_leases(session: Session, now: dt.datetime) -> int:
    """Expire every lease past its deadline; one lease that cannot be expired does not block the others.

    On PostgreSQL only the transaction holding an advisory lock reaps; the
    others skip the pass (the next one comes within a reap interval), so two
    processes never expire the same lease or race to breed on its run.
    """
    if session.get_bind().dialect.name == "postgresql" and not session.execute(
        text("SELECT pg_try_advisory_xact_lock(:key)"), {"key": REAPER_ADVISORY_LOCK}
    ).scalar():
        return 0
    expired = session.scalars(select(Lease).where(Lease.state == LeaseState.ACTIVE, Lease.deadline < now).order_by(Lease.id)).all()
    reaped = 0
    for lease in expired:
        try:
            with session.begin_nested():
                reaped += expire_lease(session, lease, now)
        except Exception:  # logged and retried next pass; every other run's queue keeps moving
            log.exception("could not expire lease %d", lease.id)
    return reaped


# Restart graces a lease gets in a row while its robot says nothing (grant_restart_grace).
MAX_RESTART_GRACES = 2


def grant_restart_grace(session: Session, now: dt.datetime, seconds: float, server_name: str | None = None) -> int:
    """After a server restart, robots get a full lease period to heartbeat again.

    While the server was down its robots could not heartbeat, so their
    leases look silent; expiring them at once would cost each trial in
    flight an attempt and risk a second robot taking it while the first is
    still measuring.

    Only the leases this restart could have interrupted: when another evohil
    server is connected to the database (PostgreSQL), the leases it was
    serving, or whose robots moved over to it, heard from their robots all
    along; only those this server granted or last extended (``served_by``)
    get the grace.  Alone (and always on SQLite), every lease in flight
    does: nobody could heartbeat anywhere.

    Bounded (issue 29): a lease gets at most ``MAX_RESTART_GRACES`` in a row
    without a word from its robot (a heartbeat, or its grant again, resets the
    count).  Without the bound a server restarting every few seconds kept a
    lease whose daemon never got it alive indefinitely, and its run with it.
    Two, not one: a second crash soon after the first still must not cost a
    measuring robot its trial.
    """
    grace = now + dt.timedelta(seconds=seconds)
    silent = [_LEASES.c.state == LeaseState.ACTIVE, _LEASES.c.deadline < grace, _LEASES.c.restart_graces < MAX_RESTART_GRACES]
    if server_name is not None and other_servers_connected(session, server_name):
        silent.append(_LEASES.c.served_by == server_name)
    # Locked in id order, skipping a lease another server's reaper is expiring
    # right now (it needs no grace then, and waiting could deadlock with it).
    locked = session.execute(select(_LEASES.c.id, _LEASES.c.trial_id).where(*silent).order_by(_LEASES.c.id).with_for_update(skip_locked=True)).all()
    if not locked:
        return 0
    session.execute(update(_LEASES).where(_LEASES.c.id.in_([row.id for row in locked])).values(deadline=grace, restart_graces=_LEASES.c.restart_graces + 1))
    session.execute(
        update(_TRIALS).where(_TRIALS.c.id.in_([row.trial_id for row in locked]), _TRIALS.c.state == TrialState.LEASED).values(lease_deadline=grace)
    )
    return len(locked)


def other_servers_connected(session: Session, server_name: str) -> int:
    """How many connections of other evohil servers the PostgreSQL database has now (0 on SQLite)."""
    return _server_connections(session, "application_name LIKE :prefix AND application_name <> :mine", server_name)


def same_name_connected(session: Session, server_name: str) -> int:
    """Connections under this server's own name that are not this one's (PostgreSQL; 0 on SQLite).

    Asked once at start-up, before this server has opened any other: a
    positive answer means two servers share a name, and each would take the
    other's leases for its own at a restart.
    """
    return _server_connections(session, "application_name = :mine AND pid <> pg_backend_pid()", server_name)


def _server_connections(session: Session, which: str, server_name: str) -> int:
    if session.get_bind().dialect.name != "postgresql":
        return 0
    return session.execute(
        text(f"SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() AND {which}"),
        {"prefix": SERVER_NAME_PREFIX + "%", "mine": SERVER_NAME_PREFIX + server_name},
    ).scalar()


def expire_lease(session: Session, lease: Lease, now: dt.datetime) -> bool:
    """Expire one lease found silent (by the reaper, or a lease request of its robot); False if it is no longer silent once its run is locked."""
    trial = session.get(Trial, lease.trial_id)
    run = run_rows.get_run(session, trial.run_id, for_update=True)  # an expiry can breed or end the run
    # Read again under the locks: on PostgreSQL a result (which locks the run
    # too) or a heartbeat (which updates the lease row) through another server
    # may have come in since the reaper's query.
    session.refresh(lease, with_for_update=True)
    if lease.state != LeaseState.ACTIVE or lease.deadline >= now:
        return False
    session.refresh(trial, with_for_update=True)
    lease.state = lease.state.check_transition(LeaseState.EXPIRED)
    lease.ended_at = now
    run_rows.record_event(session, run, "lease-expired", {"attempt": lease.attempt, "robot_id": lease.robot_id}, trial=trial, lease_id=lease.id)
    release(session, run, trial, now)
    return True


def hand_back_leases(session: Session, robot_id: int, now: dt.datetime, why: str) -> list[int]:
    """The robot's daemon has stopped (it ended its session): its leases in flight end now instead of at their deadlines.

    Ended as expired, not failed: a result the daemon still holds in its outbox
    counts when it comes, if nobody has measured the trial since (the rule for
    any late result), and the trial goes back to the queue at once.
    """
    handed_back = []
    for lease in session.scalars(select(Lease).where(Lease.robot_id == robot_id, Lease.state == LeaseState.ACTIVE).order_by(Lease.id)).all():
        trial = session.get(Trial, lease.trial_id)
        run = run_rows.get_run(session, trial.run_id, for_update=True)
        session.refresh(lease, with_for_update=True)
        if lease.state != LeaseState.ACTIVE:
            continue  # a result or the reaper came first, through another server
        session.refresh(trial, with_for_update=True)
        lease.state = lease.state.check_transition(LeaseState.EXPIRED)
        lease.ended_at = now
        run_rows.record_event(session, run, "lease-handed-back", {"attempt": lease.attempt, "robot_id": robot_id, "why": why}, trial=trial, lease_id=lease.id)
        release(session, run, trial, now)
        handed_back.append(lease.id)
    return handed_back


def _outlives_its_run(session: Session, run: Run, trial: Trial) -> bool:
    """A finished run's own trials end with it; the operator's re-measurements go on, unless the run was cancelled."""
    return run.state != RunState.CANCELLED and session.get(Individual, trial.individual_id).purpose == IndividualPurpose.VERIFY


def release(session: Session, run: Run, trial: Trial, now: dt.datetime) -> None:
    """The trial's current lease ended without a result: back to the queue, or failed."""
    trial.lease_deadline = None
    if trial.attempt >= trial.max_attempts:
        trial.state = trial.state.check_transition(TrialState.FAILED)
        trial.finished_at = now
        run_rows.record_event(session, run, "trial-failed", {"attempts": trial.attempt}, trial=trial)
        telling.handle_failed_trial(session, run, trial)
    elif run.state.is_finished() and not _outlives_its_run(session, run, trial):
        trial.state = trial.state.check_transition(TrialState.CANCELLED)
        trial.finished_at = now
        individual = session.get(Individual, trial.individual_id)
        if individual.purpose == IndividualPurpose.VERIFY:  # a cancelled run's: nothing will measure it now
            individual.status = IndividualStatus.GIVEN_UP
    else:
        trial.state = trial.state.check_transition(TrialState.QUEUED)
        run_rows.record_event(session, run, "requeued", {"next_attempt": trial.attempt + 1}, trial=trial)
