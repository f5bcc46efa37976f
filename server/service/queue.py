"""The trial queue: lease, heartbeat, result, failure, expiry.

The rules (each pinned by a test in tests/test_queue_rules.py):

* Leasing is one atomic ``UPDATE ... WHERE state='queued' ... RETURNING``
  inside a ``BEGIN IMMEDIATE`` transaction, so two robots never hold the same
  trial (optuna #820/#4002 ran one trial twice).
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

from sqlalchemy import or_, select, text, update
from sqlalchemy.orm import Session

from server.schemas import TrialResult
from server.store.db import SERVER_NAME_PREFIX
from server.service import runs as run_service
from server.service.errors import Conflict, Forbidden, InvalidInput, NotFound
from server.store.models import Individual, Lease, Robot, Run, Trial
from server.store.states import FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, RunState, TrialState


log = logging.getLogger("evohil.queue")


@dataclass(frozen=True)
class QueuePolicy:
    lease_seconds: float

    @property
    def heartbeat_seconds(self) -> float:
        # Three chances to get a heartbeat through before the lease expires.
        return self.lease_seconds / 3.0


@dataclass
class LeasedTrial:
    lease: Lease
    trial: Trial
    individual: Individual
    run: Run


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


def lease_next_trial(session: Session, robot: Robot, policy: QueuePolicy, now: dt.datetime) -> LeasedTrial | None:
    reap_expired_leases(session, now)
    robot.last_seen_at = now
    deadline = now + dt.timedelta(seconds=policy.lease_seconds)
    next_queued = (
        select(Trial.id)
        .join(Run, Run.id == Trial.run_id)
        .where(
            Trial.state == TrialState.QUEUED,
            Trial.robot_kind == robot.kind,
            Run.state == RunState.RUNNING,
            or_(Trial.pinned_robot_id.is_(None), Trial.pinned_robot_id == robot.id),
        )
        # A trial pinned to this robot (drift calibration) first, then queue order.
        .order_by(Trial.pinned_robot_id.is_(None), Trial.id)
        .limit(1)
        # PostgreSQL: a trial another robot is claiming right now is skipped, not
        # waited for (and never lost to a 0-row update); SQLite renders nothing here
        # and relies on BEGIN IMMEDIATE.
        .with_for_update(skip_locked=True, of=Trial)
        .scalar_subquery()
    )
    claimed = session.execute(
        update(Trial)
        # The state test is repeated outside the subquery so that on a server
        # without BEGIN IMMEDIATE (PostgreSQL) a concurrent claim updates 0 rows.
        .where(Trial.id == next_queued, Trial.state == TrialState.QUEUED)
        .values(state=TrialState.LEASED, robot_id=robot.id, attempt=Trial.attempt + 1, lease_deadline=deadline, leased_at=now)
        .returning(Trial.id)
        .execution_options(synchronize_session=False)
    ).scalar_one_or_none()
    if claimed is None:
        return None
    trial = session.get(Trial, claimed, populate_existing=True)
    lease = Lease(trial_id=trial.id, robot_id=robot.id, attempt=trial.attempt, state=LeaseState.ACTIVE, granted_at=now, deadline=deadline)
    session.add(lease)
    session.flush()
    run = session.get(Run, trial.run_id)
    run_service.record_event(session, run, "leased", {"robot_id": robot.id, "attempt": trial.attempt}, trial=trial, lease_id=lease.id)
    return LeasedTrial(lease, trial, session.get(Individual, trial.individual_id), run)


def _own_lease(session: Session, robot: Robot, lease_id: int, now: dt.datetime) -> Lease:
    lease = session.get(Lease, lease_id)
    if lease is None:
        raise NotFound(f"lease {lease_id} does not exist")
    if lease.robot_id != robot.id:
        raise Forbidden(f"lease {lease_id} belongs to another robot")
    robot.last_seen_at = now
    return lease


def heartbeat(session: Session, robot: Robot, lease_id: int, progress: dict | None, policy: QueuePolicy, now: dt.datetime) -> tuple[Lease, bool]:
    """Extend an active lease.  Returns (lease, abort) where abort means the run was cancelled."""
    lease = _own_lease(session, robot, lease_id, now)
    if lease.state == LeaseState.ACTIVE and lease.deadline < now:
        # Too late, as the reaper will say; it records the expiry (this transaction rolls back).
        raise Conflict(f"lease {lease_id} expired at {lease.deadline.isoformat()}; it can no longer be extended")
    if lease.state != LeaseState.ACTIVE:
        raise Conflict(f"lease {lease_id} is {lease.state.value}; it can no longer be extended")
    trial = session.get(Trial, lease.trial_id)
    run = session.get(Run, trial.run_id)
    lease.deadline = now + dt.timedelta(seconds=policy.lease_seconds)
    lease.last_heartbeat_at = now
    if progress is not None:
        lease.progress = progress
    trial.lease_deadline = lease.deadline
    return lease, run.state == RunState.CANCELLED


# ---- results ---------------------------------------------------------------------------


# A robot may send a recording of its trial under raw["replay"] (the simulated
# biped's link angles over time).  Only a new best (or a tie) keeps it: the
# page shows the best trial's, and thousands of trials' recordings would
# swell the database for nothing.
REPLAY_KEY = "replay"


def _raw_to_keep(session: Session, run: Run, trial: Trial, result: TrialResult) -> dict:
    if REPLAY_KEY not in result.raw:
        return result.raw
    best = run_service.best_real_fitness(session, run)  # reference trials only calibrate: never the best
    reference = session.get(Individual, trial.individual_id).purpose == IndividualPurpose.REFERENCE
    if not reference and (best is None or run.direction.reaches(result.fitness, best)):
        return result.raw
    return {**{k: v for k, v in result.raw.items() if k != REPLAY_KEY}, "replay_dropped": "not a new best"}


def record_result(session: Session, robot: Robot, lease_id: int, result: TrialResult, now: dt.datetime) -> RecordedResult:
    lease = _own_lease(session, robot, lease_id, now)
    trial = session.get(Trial, lease.trial_id)
    run = run_service.get_run(session, trial.run_id, for_update=True)
    rk = run_service.run_kind(run)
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
        if trial_was_failed and not fresh_copies:
            _budget_has_room(session, run, lease)

    lease.state = lease.state.check_transition(LeaseState.COMPLETED)
    lease.result_digest = digest
    lease.ended_at = now
    trial.state = trial.state.check_transition(TrialState.DONE)
    trial.fitness = result.fitness
    trial.raw_result = _raw_to_keep(session, run, trial, result)
    trial.robot_id = robot.id
    trial.lease_deadline = None
    trial.finished_at = now
    for copy in fresh_copies:  # queued after the expiry failed this trial; the late result makes them moot
        copy.state = copy.state.check_transition(TrialState.CANCELLED)
        copy.finished_at = now
    individual = session.get(Individual, trial.individual_id)
    individual.fitness = result.fitness
    individual.fitness_source = FitnessSource.REAL
    individual.fitness_trials = 1
    individual.predicted_error = None  # no longer a prediction; predicted_fitness stays for accuracy
    individual.status = IndividualStatus.EVALUATED
    late = _was_late(lease)
    run_service.record_event(session, run, "result", {"fitness": result.fitness, "late": late}, trial=trial, lease_id=lease.id)
    if individual.told:
        # The optimizer was told "given up" already; the measurement is kept and
        # shown (and counts for the run's best), but never told a second time.
        run_service.record_event(session, run, "late-result-after-tell", {"individual_id": individual.id}, trial=trial, lease_id=lease.id)
        return RecordedResult(lease, trial, late)
    run_service.calibrate_robot(session, run, robot)
    if run_service.sampling_settings(run).enabled and individual.purpose == IndividualPurpose.SEARCH:  # only the sampling plan makes twins
        run_service.settle_twins(session, individual, late=bool(fresh_copies) or trial_was_failed)
    run_service.advance(session, run)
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
        copies = session.scalars(select(Trial).where(Trial.individual_id == trial.individual_id, Trial.id > trial.id)).all()
        if all(c.state in (TrialState.QUEUED, TrialState.CANCELLED, TrialState.FAILED) and c.attempt == 0 for c in copies):
            return [c for c in copies if c.state == TrialState.QUEUED]
    raise Conflict(f"lease {lease.id} expired and trial {trial.id} has since been {_taken_over(trial)}; this result is stale")


def _budget_has_room(session: Session, run: Run, lease: Lease) -> None:
    """A failed trial gave its place in the budget to another one; its late result only counts if a place is still free.

    (When a queued fresh copy is cancelled for it, the result takes that copy's place.)
    """
    budget = run.config.get("max_real_trials")
    if budget is not None and run_service.committed_trials(session, run) >= budget:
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


def record_failure(session: Session, robot: Robot, lease_id: int, reason: str, now: dt.datetime) -> tuple[Lease, Trial]:
    lease = _own_lease(session, robot, lease_id, now)
    trial = session.get(Trial, lease.trial_id)
    run = run_service.get_run(session, trial.run_id, for_update=True)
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
    run_service.record_event(session, run, "robot-failure", {"reason": reason, "attempt": lease.attempt}, trial=trial, lease_id=lease.id)
    _release(session, run, trial, now)
    return lease, trial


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
                _expire(session, lease, now)
            reaped += 1
        except Exception:  # logged and retried next pass; every other run's queue keeps moving
            log.exception("could not expire lease %d", lease.id)
    return reaped


def grant_restart_grace(session: Session, now: dt.datetime, seconds: float, server_name: str | None = None) -> int:
    """After a server restart, robots get a full lease period to heartbeat again.

    While the server was down nobody could heartbeat, so every active lease
    looks silent; expiring them at once would cost each trial in flight an
    attempt and risk a second robot taking it while the first is still
    measuring.

    Only when this restart could have interrupted them: on PostgreSQL, if
    another evohil server is connected to the database, the robots could
    heartbeat through it all along, so a lease silent now is really silent
    and gets no grace (with several servers, one restarting must not extend
    every robot's lease).  On SQLite there is one server.
    """
    if server_name is not None and other_servers_connected(session, server_name):
        return 0
    grace = now + dt.timedelta(seconds=seconds)
    leases = session.scalars(select(Lease).where(Lease.state == LeaseState.ACTIVE, Lease.deadline < grace)).all()
    for lease in leases:
        lease.deadline = grace
        session.get(Trial, lease.trial_id).lease_deadline = grace
    return len(leases)


def other_servers_connected(session: Session, server_name: str) -> int:
    """How many connections of other evohil servers the PostgreSQL database has now (0 on SQLite)."""
    if session.get_bind().dialect.name != "postgresql":
        return 0
    return session.execute(
        text(
            "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() "
            "AND application_name LIKE :prefix AND application_name <> :mine"
        ),
        {"prefix": SERVER_NAME_PREFIX + "%", "mine": server_name},
    ).scalar()


def _expire(session: Session, lease: Lease, now: dt.datetime) -> None:
    lease.state = lease.state.check_transition(LeaseState.EXPIRED)
    lease.ended_at = now
    trial = session.get(Trial, lease.trial_id)
    run = run_service.get_run(session, trial.run_id, for_update=True)  # an expiry can breed or end the run
    run_service.record_event(session, run, "lease-expired", {"attempt": lease.attempt, "robot_id": lease.robot_id}, trial=trial, lease_id=lease.id)
    _release(session, run, trial, now)


def _release(session: Session, run: Run, trial: Trial, now: dt.datetime) -> None:
    """The trial's current lease ended without a result: back to the queue, or failed."""
    trial.lease_deadline = None
    if trial.attempt >= trial.max_attempts:
        trial.state = trial.state.check_transition(TrialState.FAILED)
        trial.finished_at = now
        run_service.record_event(session, run, "trial-failed", {"attempts": trial.attempt}, trial=trial)
        run_service.handle_failed_trial(session, run, trial)
    elif run.state.is_finished():
        trial.state = trial.state.check_transition(TrialState.CANCELLED)
        trial.finished_at = now
    else:
        trial.state = trial.state.check_transition(TrialState.QUEUED)
        run_service.record_event(session, run, "requeued", {"next_attempt": trial.attempt + 1}, trial=trial)
