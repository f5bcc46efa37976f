"""A robot holds one trial at a time (issue 29): its lease in flight, granted again or ended when it asks for another.

A server killed after a lease was committed and before its answer was sent
left the daemon without it: the daemon asked again and got a second trial,
and the first lease, never heartbeated, stalled its run.  Now, when a robot
asks for a trial while it holds one (server/service/queue.py, lease_next_trial):

* a lease it never heartbeated (nor was placed for) is granted again, the same
  lease with a fresh deadline: its first answer never reached the daemon;
* a lease it did heartbeat was started and left: it is failed as abandoned,
  with its own event, and the trial goes back to the queue.

The database holds the rule too: uq_leases_one_active_per_robot allows one
active lease per robot.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import bindparam, insert, select, text, update
from sqlalchemy.orm import Session

from server import events
from server.service import run_rows
from server.service.expiry import expire_lease, release
from server.store.models import Lease, Trial, TrialEvent
from server.store.states import LeaseState

_LEASES, _TRIALS, _EVENTS = Lease.__table__, Trial.__table__, TrialEvent.__table__

# The state is spelled as the partial index's own WHERE, so that SQLite's planner uses the index.
_HELD = select(_LEASES.c.id, _LEASES.c.last_heartbeat_at, _LEASES.c.placed_at, _LEASES.c.deadline).where(
    _LEASES.c.robot_id == bindparam("p_robot_id", type_=_LEASES.c.robot_id.type), text("leases.state = 'active'")
)
_DEADLINE = bindparam("p_deadline", type_=_LEASES.c.deadline.type)
_GRANT_AGAIN = (
    update(_LEASES)
    # Still active: on PostgreSQL another server's reaper may have expired it since the probe.
    .where(_LEASES.c.id == bindparam("p_lease_id", type_=_LEASES.c.id.type), _LEASES.c.state == LeaseState.ACTIVE)
    .values(deadline=_DEADLINE, restart_graces=0)
    .returning(_LEASES.c.trial_id, _LEASES.c.robot_id, _LEASES.c.attempt, _LEASES.c.granted_at)
)
_TRIAL_DEADLINE = (
    update(_TRIALS)
    .where(_TRIALS.c.id == bindparam("p_trial_id", type_=_TRIALS.c.id.type))
    .values(lease_deadline=_DEADLINE)
    .returning(_TRIALS.c.id, _TRIALS.c.run_id, _TRIALS.c.individual_id, _TRIALS.c.trial_seconds, _TRIALS.c.trial_seed)
)

ABANDONED = "abandoned: the robot's daemon asked for another trial while it held this one"


@dataclass(frozen=True)
class GrantedAgain:
    lease_id: int
    attempt: int
    trial: Any  # the trial's row: id, run_id, individual_id, trial_seconds, trial_seed


def lease_held(session: Session, robot_id: int):
    """The robot's active lease (id, last_heartbeat_at, placed_at, deadline), or None: an indexed probe on every lease request."""
    return session.execute(_HELD, {"p_robot_id": robot_id}).one_or_none()


def never_heard_from(held, now: dt.datetime) -> bool:
    """The daemon never said it got this lease: no heartbeat, no placement, and it has not lapsed."""
    return held.last_heartbeat_at is None and held.placed_at is None and held.deadline >= now


def grant_again(session: Session, lease_id: int, deadline: dt.datetime) -> GrantedAgain | None:
    """The same lease, with a fresh deadline (and its restart graces counted from here); None if it ended meanwhile."""
    lease = session.execute(_GRANT_AGAIN, {"p_lease_id": lease_id, "p_deadline": deadline}).one_or_none()
    if lease is None:
        return None
    trial = session.execute(_TRIAL_DEADLINE, {"p_trial_id": lease.trial_id, "p_deadline": deadline}).one()
    session.execute(
        insert(_EVENTS),
        {"run_id": trial.run_id, "trial_id": trial.id, "lease_id": lease_id, "event": "lease-granted-again",
         "detail": {"robot_id": lease.robot_id, "attempt": lease.attempt, "first_granted_at": lease.granted_at.isoformat()}},
    )
    events.pending(session, "lease-granted-again", run_id=trial.run_id, trial_id=trial.id, lease_id=lease_id, robot_id=lease.robot_id, attempt=lease.attempt)
    return GrantedAgain(lease_id, lease.attempt, trial)


def end_abandoned_lease(session: Session, lease_id: int, now: dt.datetime) -> None:
    """Failed as the daemon would have reported it; one already past its deadline is expired, as the reaper would.

    (On PostgreSQL the reaper pass may be another server's, so a lapsed lease can still be active here.)
    """
    lease = session.get(Lease, lease_id)
    if lease.deadline < now:
        expire_lease(session, lease, now)
    else:
        trial = session.get(Trial, lease.trial_id)
        run = run_rows.get_run(session, trial.run_id, for_update=True)  # first, as every path that ends a lease locks it
        session.refresh(lease, with_for_update=True)
        session.refresh(trial, with_for_update=True)
        if lease.state == LeaseState.ACTIVE:
            lease.state = lease.state.check_transition(LeaseState.FAILED)
            lease.failure_reason = trial.failure_reason = ABANDONED
            lease.ended_at = now
            detail = {"attempt": lease.attempt, "robot_id": lease.robot_id, "last_heartbeat_at": lease.last_heartbeat_at.isoformat() if lease.last_heartbeat_at else None}
            run_rows.record_event(session, run, "lease-abandoned", detail, trial=trial, lease_id=lease.id)
            release(session, run, trial, now)
    session.flush()  # before the next grant's insert: the database allows one active lease per robot
