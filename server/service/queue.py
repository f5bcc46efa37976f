"""The trial queue: lease, heartbeat, result, failure, expiry.

The rules (each pinned by a test in tests/test_queue_rules.py):

* Leasing is one atomic ``UPDATE ... WHERE state='queued' ... RETURNING``
  inside a ``BEGIN IMMEDIATE`` transaction on SQLite, and with ``FOR UPDATE
  SKIP LOCKED`` on PostgreSQL, so two robots never hold the same trial
  (optuna #820/#4002 ran one trial twice).
* A lease not heartbeated before its deadline expires; its trial goes back
  to the queue and the next lease is attempt + 1.  After ``max_attempts``
  leases that expired or failed the trial is failed and the run's policy
  decides (fresh copy or give up), recorded as an event either way.
* A result is accepted on an active lease, and also on an expired lease
  whose trial nobody has leased since, even when that expiry used up the
  trial's last attempt: a measurement costs robot time, and throwing it away
  is what hurt Optuna users (#2574, #3198).  Once another robot holds or
  finished the trial (or a fresh copy of it), the late result is a 409 that
  changes nothing.  A late result for a candidate the optimizer was already
  told about (as given up) is stored and shown, never told again.
* Posting the same result twice returns the same answer and stores it once;
  a different result on a completed lease is a 409.
* A robot can only touch its own leases (403).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
from dataclasses import dataclass

from sqlalchemy import BindParameter, bindparam, exists, false, insert, or_, select, update
from sqlalchemy.orm import Session

from server.schemas import LeaseRequest, TrialResult
from server.service import held_leases, run_rows
from server.service.errors import Conflict, Forbidden, NotFound
from server.service.robots import RobotIdentity, robot_named
from robot_kinds.base import START_POSE_OPERATOR, PoseMark
from server.store.models import Individual, Lease, Run, RunRobot, Trial, TrialEvent
from server.store.states import IndividualPurpose, LeaseState, RunState, TrialState
from server.service.expiry import reap_expired_leases



log = logging.getLogger("evohil.queue")


@dataclass(frozen=True)
class QueuePolicy:
    lease_seconds: float

    @property
    def heartbeat_seconds(self) -> float:
        # Three chances to get a heartbeat through before the lease expires.
        return self.lease_seconds / 3.0


@dataclass(frozen=True)
class LeasedTrial:
    """What a robot needs to run a leased trial, read in the lease's own transaction."""

    lease_id: int
    trial_id: int
    run_id: int
    attempt: int
    deadline: dt.datetime
    trial_seconds: float
    trial_seed: int
    genome: str  # the stored genome text (run_kind.genome_value gives its JSON form)
    run_kind: run_rows.RunKind
    start_pose: dict  # the run config's start_pose, as stored ({} for runs from before it existed)
    start_mark: PoseMark | None = None  # start_pose.pose_card: the mark the robot is put on for this trial


@dataclass(frozen=True)
class Heartbeat:
    deadline: dt.datetime
    abort: bool  # the run was cancelled: stop the trial
    placed: bool = False  # start-pose policy operator: the robot was confirmed placed


@dataclass
class RecordedResult:
    lease: Lease
    trial: Trial
    late: bool
    repeated: bool = False  # the same result posted again: stored once, answered the same


def result_digest(result: TrialResult) -> str:
    canonical = json.dumps({"fitness": result.fitness, "raw": result.raw}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


# ---- leasing ---------------------------------------------------------------------------


# The three robot endpoints are the server's hot path (one lease, a few
# heartbeats and one result per trial, from every robot).  Leasing and
# heartbeats are Core statements on the tables, not ORM loads and flushes,
# and each is built once, here, with bound parameters: building a statement
# and its cache key cost more than running it (0.26 against 0.12 ms, measured;
# docs/benchmarks.md).  A result keeps the ORM for the queue's rules (late
# results, repeats); twins, calibration and breeding are the conductor's.
_LEASES, _TRIALS, _RUNS, _INDIVIDUALS, _EVENTS, _RUN_ROBOTS = (m.__table__ for m in (Lease, Trial, Run, Individual, TrialEvent, RunRobot))


def _param(name: str, column) -> BindParameter:
    return bindparam(name, type_=column.type)  # typed as the column, so timestamps are stored as everywhere else


_NOW = _param("p_now", _LEASES.c.deadline)
_DEADLINE = _param("p_deadline", _LEASES.c.deadline)
_ROBOT_ID = _param("p_robot_id", _TRIALS.c.robot_id)
_LEASE_ID = _param("p_lease_id", _LEASES.c.id)

_ANY_LEASE_EXPIRED = select(_LEASES.c.id).where(_LEASES.c.state == LeaseState.ACTIVE, _LEASES.c.deadline < _NOW).limit(1)

_NEXT_QUEUED = (
    select(_TRIALS.c.id)
    .join(_RUNS, _RUNS.c.id == _TRIALS.c.run_id)
    .where(
        _TRIALS.c.state == TrialState.QUEUED,
        _TRIALS.c.robot_kind == _param("p_robot_kind", _TRIALS.c.robot_kind),
        # A paused run's trials wait.  A finished run's queue is empty (finish_run
        # cancels it) but for the re-measurements its operator asked since.
        _RUNS.c.state != RunState.PAUSED,
        or_(_TRIALS.c.pinned_robot_id.is_(None), _TRIALS.c.pinned_robot_id == _ROBOT_ID),
        # The run's restrictions (issue 14): a class, and an allow-list.
        or_(_RUNS.c.robot_class.is_(None), _RUNS.c.robot_class == _param("p_robot_class", _RUNS.c.robot_class)),
        or_(
            _RUNS.c.robots_restricted == false(),
            exists().where(_RUN_ROBOTS.c.run_id == _RUNS.c.id, _RUN_ROBOTS.c.robot_id == _ROBOT_ID),
        ),
    )
    # A trial pinned to this robot (drift calibration) first, then queue order.
    .order_by(_TRIALS.c.pinned_robot_id.is_(None), _TRIALS.c.id)
    .limit(1)
    # PostgreSQL: a trial another robot is claiming right now is skipped, not
    # waited for (and never lost to a 0-row update); SQLite renders nothing here
    # and relies on BEGIN IMMEDIATE.
    .with_for_update(skip_locked=True, of=_TRIALS)
    .scalar_subquery()
)
_CLAIM = (
    update(_TRIALS)
    # The state test is repeated outside the subquery so that on a server
    # without BEGIN IMMEDIATE (PostgreSQL) a concurrent claim updates 0 rows.
    .where(_TRIALS.c.id == _NEXT_QUEUED, _TRIALS.c.state == TrialState.QUEUED)
    .values(state=TrialState.LEASED, robot_id=_ROBOT_ID, attempt=_TRIALS.c.attempt + 1, lease_deadline=_DEADLINE, leased_at=_NOW)
    .returning(_TRIALS.c.id, _TRIALS.c.run_id, _TRIALS.c.individual_id, _TRIALS.c.attempt, _TRIALS.c.trial_seconds, _TRIALS.c.trial_seed)
)
_NEW_LEASE = insert(_LEASES).returning(_LEASES.c.id)
# The lease's provenance columns, and the fields of the daemon's declaration they hold.
_DECLARED = (("backend", "backend"), ("backend_version", "backend_version"), ("firmware", "firmware"), ("daemon_host", "host"))
_NEW_EVENT = insert(_EVENTS)
_WHAT_TO_RUN = (
    select(_RUNS.c.robot_kind, _RUNS.c.config, _INDIVIDUALS.c.genome)
    .join(_INDIVIDUALS, _INDIVIDUALS.c.run_id == _RUNS.c.id)
    .where(_INDIVIDUALS.c.id == _param("p_individual_id", _INDIVIDUALS.c.id))
)

_EXTENDABLE = (
    _LEASES.c.id == _LEASE_ID,
    _LEASES.c.robot_id == _ROBOT_ID,
    _LEASES.c.state == LeaseState.ACTIVE,
    _LEASES.c.deadline >= _NOW,
)
_SERVED_BY = _param("p_served_by", _LEASES.c.served_by)
_EXTEND = update(_LEASES).where(*_EXTENDABLE).values(deadline=_DEADLINE, last_heartbeat_at=_NOW, served_by=_SERVED_BY, restart_graces=0).returning(_LEASES.c.trial_id, _LEASES.c.placed_at)
_EXTEND_WITH_PROGRESS = _EXTEND.values(progress=_param("p_progress", _LEASES.c.progress))
_TRIAL_DEADLINE = (
    update(_TRIALS).where(_TRIALS.c.id == _param("p_trial_id", _TRIALS.c.id)).values(lease_deadline=_DEADLINE).returning(_TRIALS.c.run_id, _TRIALS.c.individual_id)
)
_RUN_STATE = select(_RUNS.c.state).where(_RUNS.c.id == _param("p_run_id", _RUNS.c.id))
_PURPOSE = select(_INDIVIDUALS.c.purpose).where(_INDIVIDUALS.c.id == _param("p_individual_id", _INDIVIDUALS.c.id))
_LEASE_OWNER = (
    select(_LEASES.c.robot_id, _TRIALS.c.run_id).join(_TRIALS, _TRIALS.c.id == _LEASES.c.trial_id).where(_LEASES.c.id == _LEASE_ID)
)
_LEASE_TRIAL_INDIVIDUAL = (
    select(Lease, Trial, Individual)
    .join(Trial, Trial.id == Lease.trial_id)
    .join(Individual, Individual.id == Trial.individual_id)
    .where(Lease.id == _LEASE_ID)
    # The trial's row too: a claim on another server skips it (SKIP LOCKED)
    # instead of leasing it again under a late result that is counting.
    .with_for_update(of=(_LEASES, _TRIALS))
    .execution_options(populate_existing=True)
)


def lease_next_trial(
    session: Session, robot: RobotIdentity, policy: QueuePolicy, now: dt.datetime, served_by: str | None = None, declared: LeaseRequest | None = None
) -> LeasedTrial | None:
    """The next trial for this robot, leased to it; ``served_by`` is this server's name (``Settings.server_name``).

    ``declared`` is what the daemon said measures: stored with the lease.

    A robot holds one trial at a time (issue 29).  Asking again while it holds
    a lease it never heartbeated means the grant's answer was lost on its way:
    that same lease is granted again, with a fresh deadline.  A lease it did
    heartbeat, and then left to ask for another, was abandoned: it is failed
    with its own event, and the robot gets the next trial.
    """
    # Leasing also reaps, so a queue keeps moving between reaper passes; the
    # indexed probe keeps that to one cheap query when nothing has expired.
    if session.execute(_ANY_LEASE_EXPIRED, {"p_now": now}).first():
        reap_expired_leases(session, now)
    deadline = now + dt.timedelta(seconds=policy.lease_seconds)
    if (held := held_leases.lease_held(session, robot.id)) is not None:
        if held_leases.never_heard_from(held, now):
            if (granted := held_leases.grant_again(session, held.id, deadline)) is not None:
                return _leased_trial(session, granted.lease_id, granted.trial, granted.attempt, deadline)
        else:
            held_leases.end_abandoned_lease(session, held.id, now)
    claimed = session.execute(
        _CLAIM, {"p_robot_id": robot.id, "p_robot_kind": robot.kind, "p_robot_class": robot.robot_class, "p_deadline": deadline, "p_now": now}
    ).one_or_none()
    if claimed is None:
        return None
    lease_id = session.execute(
        _NEW_LEASE,
        {
            "trial_id": claimed.id,
            "robot_id": robot.id,
            "attempt": claimed.attempt,
            "state": LeaseState.ACTIVE,
            "granted_at": now,
            "deadline": deadline,
            "served_by": served_by,
            **{column: getattr(declared, field, None) for column, field in _DECLARED},
        },
    ).scalar_one()
    session.execute(
        _NEW_EVENT,
        {"run_id": claimed.run_id, "trial_id": claimed.id, "lease_id": lease_id, "event": "leased", "detail": {"robot_id": robot.id, "attempt": claimed.attempt}},
    )
    return _leased_trial(session, lease_id, claimed, claimed.attempt, deadline)


def _leased_trial(session: Session, lease_id: int, trial, attempt: int, deadline: dt.datetime) -> LeasedTrial:
    """What the robot is sent for a lease; ``trial``: a row with the trial's id, run_id, individual_id, trial_seconds and trial_seed."""
    robot_kind, config, genome = session.execute(_WHAT_TO_RUN, {"p_individual_id": trial.individual_id}).one()
    run_kind = run_rows.run_kind_of(robot_kind, config)
    return LeasedTrial(
        lease_id=lease_id,
        trial_id=trial.id,
        run_id=trial.run_id,
        attempt=attempt,
        deadline=deadline,
        trial_seconds=trial.trial_seconds,
        trial_seed=trial.trial_seed,
        genome=genome,
        run_kind=run_kind,
        start_pose=config.get("start_pose") or {},
        start_mark=run_kind.start_mark(trial.trial_seed),
    )


_BEING_BRED = (
    select(_RUNS.c.id)
    .where(_RUNS.c.due_at.is_not(None), _RUNS.c.state == RunState.RUNNING, _RUNS.c.robot_kind == _param("p_robot_kind", _RUNS.c.robot_kind))
    .limit(1)
)


def trial_coming(session: Session, robot_kind: str) -> bool:
    """Nothing to lease now, but a running run of the kind waits for the conductor: its next trials are coming.

    (Its class or robot restrictions may still leave this robot out: the hint only says when to ask again.)
    """
    return session.execute(_BEING_BRED, {"p_robot_kind": robot_kind}).first() is not None


# A generation barrier: a running run this robot may serve still has trials on other robots, whose results
# breed the next batch.  Leases past their deadline do not count: their trials go back to the queue.
_IN_FLIGHT_FOR_ROBOT = (
    select(_TRIALS.c.id)
    .join(_RUNS, _RUNS.c.id == _TRIALS.c.run_id)
    .where(
        _TRIALS.c.state == TrialState.LEASED,
        _TRIALS.c.lease_deadline >= _NOW,
        _RUNS.c.state == RunState.RUNNING,
        _RUNS.c.robot_kind == _param("p_robot_kind", _RUNS.c.robot_kind),
        or_(_RUNS.c.robot_class.is_(None), _RUNS.c.robot_class == _param("p_robot_class", _RUNS.c.robot_class)),
        or_(
            _RUNS.c.robots_restricted == false(),
            exists().where(_RUN_ROBOTS.c.run_id == _RUNS.c.id, _RUN_ROBOTS.c.robot_id == _ROBOT_ID),
        ),
    )
    .limit(1)
)


def trials_in_flight(session: Session, robot: RobotIdentity, now: dt.datetime) -> bool:
    """Nothing to lease now, but a running run this robot may serve waits for other robots' trials (issue 28: not idle)."""
    params = {"p_robot_kind": robot.kind, "p_robot_class": robot.robot_class, "p_robot_id": robot.id, "p_now": now}
    return session.execute(_IN_FLIGHT_FOR_ROBOT, params).first() is not None


_QUEUED_FOR_KIND = (
    select(_TRIALS.c.id)
    .join(_RUNS, _RUNS.c.id == _TRIALS.c.run_id)
    .where(_TRIALS.c.state == TrialState.QUEUED, _RUNS.c.state == RunState.RUNNING, _RUNS.c.robot_kind == _param("p_robot_kind", _RUNS.c.robot_kind))
    .limit(1)
)


def trial_queued(session: Session, robot_kind: str) -> bool:
    """Some trial of a running run of the kind is queued (a read: whether a lease is worth its write transaction)."""
    return session.execute(_QUEUED_FOR_KIND, {"p_robot_kind": robot_kind}).first() is not None


def confirm_placed(session: Session, robot_name: str, now: dt.datetime, lease_id: int | None = None) -> tuple[Lease, int]:
    """Start-pose policy operator: someone put the robot in place for the trial it holds; its daemon starts it at the next heartbeat.

    Only a daemon that said it waits (its heartbeat's ``awaiting_placement``) is
    confirmed, and with ``lease_id`` only that attempt: a late or repeated click
    must not pass for a placement of the robot's next trial.
    """
    robot = robot_named(session, robot_name)
    waiting = session.scalars(
        select(Lease).where(Lease.robot_id == robot.id, Lease.state == LeaseState.ACTIVE, Lease.deadline >= now).order_by(Lease.id.desc()).limit(1)
    ).first()
    if waiting is None:
        raise Conflict(f"robot {robot_name!r} holds no trial right now: there is nothing to place it for")
    if lease_id is not None and waiting.id != lease_id:
        raise Conflict(f"robot {robot_name!r} no longer holds lease {lease_id} (it holds lease {waiting.id} now); confirm the placement for that one")
    run = run_rows.get_run(session, session.get(Trial, waiting.trial_id).run_id)
    if (run.config.get("start_pose") or {}).get("policy") != START_POSE_OPERATOR:
        raise Conflict(f"run {run.id}, whose trial robot {robot_name!r} holds, does not wait for the robot to be placed (its start_pose policy is not operator)")
    if waiting.placed_at is None:
        if (waiting.progress or {}).get("awaiting_placement") is not True:
            raise Conflict(f"robot {robot_name!r}'s daemon has not said yet that it waits to be placed for lease {waiting.id}; confirm once the page shows it waiting")
        waiting.placed_at = now
        run_rows.record_event(session, run, "placed", {"robot_id": robot.id}, trial=session.get(Trial, waiting.trial_id), lease_id=waiting.id)
    return waiting, run.id


def _check_owner(lease_id: int, owner_id: int | None, robot: RobotIdentity) -> None:
    """404 for a lease that does not exist (``owner_id`` None), 403 for another robot's."""
    if owner_id is None:
        raise NotFound(f"lease {lease_id} does not exist")
    if owner_id != robot.id:
        raise Forbidden(f"lease {lease_id} belongs to another robot")


def lock_own_lease(session: Session, robot: RobotIdentity, lease_id: int) -> tuple[Run, Lease, Trial, Individual]:
    """The run of one of this robot's leases, locked, and then the lease, its trial and individual, read fresh.

    The run first: an expiry (``_expire``) locks it too, so on PostgreSQL,
    where another server may be expiring this very lease, what is read here
    is what that expiry left, never a state from before it.
    """
    owner = session.execute(_LEASE_OWNER, {"p_lease_id": lease_id}).one_or_none()
    _check_owner(lease_id, owner.robot_id if owner else None, robot)
    run = run_rows.get_run(session, owner.run_id, for_update=True)
    lease, trial, individual = session.execute(_LEASE_TRIAL_INDIVIDUAL, {"p_lease_id": lease_id}).one()
    return run, lease, trial, individual


def heartbeat(
    session: Session, robot: RobotIdentity, lease_id: int, progress: dict | None, policy: QueuePolicy, now: dt.datetime, served_by: str | None = None
) -> Heartbeat:
    """Extend an active lease; abort says the run was cancelled."""
    deadline = now + dt.timedelta(seconds=policy.lease_seconds)
    params = {"p_lease_id": lease_id, "p_robot_id": robot.id, "p_now": now, "p_deadline": deadline, "p_served_by": served_by}
    if progress is None:  # no progress sent: the last one stays
        extended = session.execute(_EXTEND, params).one_or_none()
    else:
        extended = session.execute(_EXTEND_WITH_PROGRESS, {**params, "p_progress": progress}).one_or_none()
    if extended is None:
        _refuse_heartbeat(session, robot, lease_id, now)
    run_id, individual_id = session.execute(_TRIAL_DEADLINE, {"p_trial_id": extended.trial_id, "p_deadline": deadline}).one()
    run_state = session.execute(_RUN_STATE, {"p_run_id": run_id}).scalar_one()
    # A cancel stops the run's own trials; a re-measurement its operator asked for runs on
    # (queued ones were cancelled with the run; one asked since is wanted after the cancel).
    abort = run_state == RunState.CANCELLED and session.execute(_PURPOSE, {"p_individual_id": individual_id}).scalar_one() != IndividualPurpose.VERIFY
    return Heartbeat(deadline, abort=abort, placed=extended.placed_at is not None)


def _refuse_heartbeat(session: Session, robot: RobotIdentity, lease_id: int, now: dt.datetime) -> None:
    """Why a heartbeat extended nothing, as the error the robot gets."""
    lease = session.get(Lease, lease_id)
    _check_owner(lease_id, lease.robot_id if lease else None, robot)
    if lease.state == LeaseState.ACTIVE and lease.deadline < now:
        # Too late, as the reaper will say; it records the expiry (this transaction rolls back).
        raise Conflict(f"lease {lease_id} expired at {lease.deadline.isoformat()}; it can no longer be extended")
    raise Conflict(f"lease {lease_id} is {lease.state.value}; it can no longer be extended")


