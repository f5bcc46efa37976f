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

from sqlalchemy import BindParameter, bindparam, exists, false, insert, or_, select, text, update
from sqlalchemy.orm import Session

from server.schemas import LeaseRequest, TrialResult
from server.store.db import SERVER_NAME_PREFIX
from server.service import run_rows, telling
from server.service.errors import Conflict, Forbidden, InvalidInput, NotFound
from server.service.robots import RobotIdentity, robot_named
from robot_kinds.base import START_POSE_OPERATOR
from server.store.models import Individual, Lease, Run, RunRobot, Trial, TrialEvent
from server.store.states import FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, RunState, TrialState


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
_EXTEND = update(_LEASES).where(*_EXTENDABLE).values(deadline=_DEADLINE, last_heartbeat_at=_NOW, served_by=_SERVED_BY).returning(_LEASES.c.trial_id, _LEASES.c.placed_at)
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
    """
    # Leasing also reaps, so a queue keeps moving between reaper passes; the
    # indexed probe keeps that to one cheap query when nothing has expired.
    if session.execute(_ANY_LEASE_EXPIRED, {"p_now": now}).first():
        reap_expired_leases(session, now)
    deadline = now + dt.timedelta(seconds=policy.lease_seconds)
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
    robot_kind, config, genome = session.execute(_WHAT_TO_RUN, {"p_individual_id": claimed.individual_id}).one()
    return LeasedTrial(
        lease_id=lease_id,
        trial_id=claimed.id,
        run_id=claimed.run_id,
        attempt=claimed.attempt,
        deadline=deadline,
        trial_seconds=claimed.trial_seconds,
        trial_seed=claimed.trial_seed,
        genome=genome,
        run_kind=run_rows.run_kind_of(robot_kind, config),
        start_pose=config.get("start_pose") or {},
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


def _lock_own_lease(session: Session, robot: RobotIdentity, lease_id: int) -> tuple[Run, Lease, Trial, Individual]:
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


# ---- results ---------------------------------------------------------------------------


# A robot may send a recording of its trial under raw["replay"] (the simulated
# biped's link angles over time).  Only a new best (or a tie) keeps it: the
# page shows the best trial's, and thousands of trials' recordings would
# swell the database for nothing.
REPLAY_KEY = "replay"


def _raw_to_keep(session: Session, run: Run, individual: Individual, result: TrialResult) -> dict:
    if REPLAY_KEY not in result.raw:
        return result.raw
    best = run_rows.best_real_fitness(session, run)  # reference trials only calibrate: never the best
    reference = individual.purpose == IndividualPurpose.REFERENCE
    if not reference and (best is None or run.direction.reaches(result.fitness, best)):
        return result.raw
    return {**{k: v for k, v in result.raw.items() if k != REPLAY_KEY}, "replay_dropped": "not a new best"}


def record_result(session: Session, robot: RobotIdentity, lease_id: int, result: TrialResult, now: dt.datetime) -> RecordedResult:
    run, lease, trial, individual = _lock_own_lease(session, robot, lease_id)
    rk = run_rows.run_kind(run)
    low, high = rk.kind.fitness_range(rk.options)
    if not low <= result.fitness <= high:
        raise InvalidInput(f"fitness {result.fitness:g} is outside the range [{low:g}, {high:g}] declared by robot kind {rk.kind.name}")
    digest = result_digest(result)

    if lease.state == LeaseState.COMPLETED:
        if lease.result_digest == digest:
            return RecordedResult(lease, trial, late=_was_late(lease), repeated=True)  # the same answer, stored once
        raise Conflict(f"lease {lease_id} already has a different result; the first one stands")
    if lease.state == LeaseState.FAILED:
        raise Conflict(f"lease {lease_id} was reported as failed; a result cannot follow")
    fresh_copies: list[Trial] = []
    trial_was_failed = trial.state == TrialState.FAILED
    if lease.state == LeaseState.EXPIRED:
        fresh_copies = _late_result_allowed(session, lease, trial)
        if trial_was_failed and not fresh_copies and individual.purpose != IndividualPurpose.VERIFY:  # the operator's are on top of the budget
            _budget_has_room(session, run, lease)

    lease.state = lease.state.check_transition(LeaseState.COMPLETED)
    lease.result_digest = digest
    lease.ended_at = now
    lease.battery_start_v, lease.battery_end_v = result.battery_start_v, result.battery_end_v
    trial.state = trial.state.check_transition(TrialState.DONE)
    trial.fitness = result.fitness
    trial.raw_result = _raw_to_keep(session, run, individual, result)
    trial.robot_id = robot.id
    trial.lease_deadline = None
    trial.finished_at = now
    for copy in fresh_copies:  # queued after the expiry failed this trial; the late result makes them moot
        copy.state = copy.state.check_transition(TrialState.CANCELLED)
        copy.finished_at = now
    individual.fitness = result.fitness
    individual.fitness_source = FitnessSource.REAL
    individual.fitness_trials = 1
    individual.predicted_error = None  # no longer a prediction; predicted_fitness stays for accuracy
    individual.status = IndividualStatus.EVALUATED
    late = _was_late(lease)
    run_rows.record_event(session, run, "result", {"fitness": result.fitness, "late": late}, trial=trial, lease_id=lease.id)
    if individual.told:
        # The optimizer was told "given up" already; the measurement is kept and
        # shown (and counts for the run's best), but never told a second time.
        run_rows.record_event(session, run, "late-result-after-tell", {"individual_id": individual.id}, trial=trial, lease_id=lease.id)
        return RecordedResult(lease, trial, late)
    # Twins, calibration, telling and breeding are the conductor's, beside this request.
    telling.result_landed(session, run, trial, individual, now)
    return RecordedResult(lease, trial, late)


def _late_result_allowed(session: Session, lease: Lease, trial: Trial) -> list[Trial]:
    """A result on an expired lease counts if nobody has taken the trial over since; else 409.

    Taken over means leased again, or done.  When the expiry used up the
    trial's last attempt the trial is failed; the result still counts then,
    and any fresh copy still waiting in the queue is returned to be cancelled.
    """
    ours = trial.attempt == lease.attempt
    if ours and trial.state == TrialState.QUEUED:
        return []
    if ours and trial.state == TrialState.FAILED:
        # Only copies queued after this one failed; earlier copies failed before it and do not matter.
        # Locked, so that a copy a claim is leasing right now is seen leased, never cancelled under it.
        copies = session.scalars(
            select(Trial).where(Trial.individual_id == trial.individual_id, Trial.id > trial.id)
            .order_by(Trial.id)
            .with_for_update()
            .execution_options(populate_existing=True)
        ).all()
        if all(c.state in (TrialState.QUEUED, TrialState.CANCELLED, TrialState.FAILED) and c.attempt == 0 for c in copies):
            return [c for c in copies if c.state == TrialState.QUEUED]
    raise Conflict(f"lease {lease.id} expired and trial {trial.id} has since been {_taken_over(trial)}; this result is stale")


def _budget_has_room(session: Session, run: Run, lease: Lease) -> None:
    """A failed trial gave its place in the budget to another one; its late result only counts if a place is still free.

    (When a queued fresh copy is cancelled for it, the result takes that copy's place.)
    """
    budget = run.config.get("max_real_trials")
    if budget is not None and run_rows.committed_trials(session, run) >= budget:
        raise Conflict(
            f"lease {lease.id} expired and its trial was failed; the run's real-trial budget of {budget} is spent since, so this late result cannot count"
        )


def _was_late(lease: Lease) -> bool:
    # Past the deadline, whether or not the reaper had noticed yet.
    return lease.ended_at is not None and lease.ended_at > lease.deadline


def _taken_over(trial: Trial) -> str:
    if trial.state == TrialState.LEASED:
        return f"leased again (attempt {trial.attempt})"
    return {
        TrialState.DONE: "completed by another lease",
        TrialState.QUEUED: "leased and released again",
        TrialState.FAILED: "failed, and a fresh copy of it leased or measured",
    }.get(
        trial.state, trial.state.value
    )


def record_failure(session: Session, robot: RobotIdentity, lease_id: int, reason: str, now: dt.datetime) -> tuple[Lease, Trial]:
    run, lease, trial, _individual = _lock_own_lease(session, robot, lease_id)
    if lease.state == LeaseState.FAILED:
        if lease.failure_reason == reason:
            return lease, trial
        raise Conflict(f"lease {lease_id} was already reported as failed")
    if lease.state != LeaseState.ACTIVE:
        raise Conflict(f"lease {lease_id} is {lease.state.value}; a failure cannot be reported on it")
    lease.state = lease.state.check_transition(LeaseState.FAILED)
    lease.ended_at = now
    lease.failure_reason = reason
    trial.failure_reason = reason
    run_rows.record_event(session, run, "robot-failure", {"reason": reason, "attempt": lease.attempt}, trial=trial, lease_id=lease.id)
    _release(session, run, trial, now)
    return lease, trial


def give_back_abandoned_leases(session: Session, robot: RobotIdentity, now: dt.datetime) -> list[int]:
    """A daemon (re)starting its session holds no trial yet: a lease of the robot still active is one its
    previous run never finished (it crashed mid-trial).  Each is failed now, as that daemon would have
    reported, so its trial goes back to the queue at once instead of waiting out its deadline."""
    abandoned = session.scalars(select(Lease.id).where(Lease.robot_id == robot.id, Lease.state == LeaseState.ACTIVE).order_by(Lease.id)).all()
    for lease_id in abandoned:
        record_failure(session, robot, lease_id, "the robot's daemon restarted before it finished this trial", now)
    return list(abandoned)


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
                reaped += _expire(session, lease, now)
        except Exception:  # logged and retried next pass; every other run's queue keeps moving
            log.exception("could not expire lease %d", lease.id)
    return reaped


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
    """
    grace = now + dt.timedelta(seconds=seconds)
    silent = [_LEASES.c.state == LeaseState.ACTIVE, _LEASES.c.deadline < grace]
    if server_name is not None and other_servers_connected(session, server_name):
        silent.append(_LEASES.c.served_by == server_name)
    # Locked in id order, skipping a lease another server's reaper is expiring
    # right now (it needs no grace then, and waiting could deadlock with it).
    locked = session.execute(select(_LEASES.c.id, _LEASES.c.trial_id).where(*silent).order_by(_LEASES.c.id).with_for_update(skip_locked=True)).all()
    if not locked:
        return 0
    session.execute(update(_LEASES).where(_LEASES.c.id.in_([row.id for row in locked])).values(deadline=grace))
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


def _expire(session: Session, lease: Lease, now: dt.datetime) -> bool:
    """Expire one lease the reaper found silent; False if it is no longer silent once its run is locked."""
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
    _release(session, run, trial, now)
    return True


def _outlives_its_run(session: Session, run: Run, trial: Trial) -> bool:
    """A finished run's own trials end with it; the operator's re-measurements go on, unless the run was cancelled."""
    return run.state != RunState.CANCELLED and session.get(Individual, trial.individual_id).purpose == IndividualPurpose.VERIFY


def _release(session: Session, run: Run, trial: Trial, now: dt.datetime) -> None:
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
