"""A robot's result and failure reports: stored once, late ones where the rules allow (server/service/queue.py has them), then the run service's hook."""

from __future__ import annotations

import datetime as dt
import logging

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.schemas import TrialResult
from server.service import run_rows, telling
from server.service.errors import Conflict, InvalidInput
from server.service.robots import RobotIdentity
from server.store.models import Individual, Lease, Run, Trial
from server.store.states import FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, TrialState
from server.service.expiry import release
from server.service.queue import RecordedResult, lock_own_lease, result_digest


log = logging.getLogger("evohil.queue")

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
    run, lease, trial, individual = lock_own_lease(session, robot, lease_id)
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


# Attempts a trial may be given back (its robot never started it) before further failures count anyway:
# a daemon whose robot fails before every start must not hold a trial in the queue forever.
MAX_ATTEMPTS_GIVEN_BACK = 10


def record_failure(
    session: Session, robot: RobotIdentity, lease_id: int, reason: str, now: dt.datetime, started: bool = True
) -> tuple[Lease, Trial]:
    """The robot says the attempt failed; ``started=False``: before the trial began on it, so the attempt is given back (issue 29)."""
    run, lease, trial, _individual = lock_own_lease(session, robot, lease_id)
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
    detail = {"reason": reason, "attempt": lease.attempt}
    if not started and _attempts_given_back(session, trial) < MAX_ATTEMPTS_GIVEN_BACK:
        # The robot never ran it: no robot time was spent, so no attempt is used up.
        lease.attempt_counted = False
        trial.attempt -= 1
        detail["attempt_counted"] = False
    run_rows.record_event(session, run, "robot-failure", detail, trial=trial, lease_id=lease.id)
    release(session, run, trial, now)
    return lease, trial


def _attempts_given_back(session: Session, trial: Trial) -> int:
    return session.scalar(select(func.count()).where(Lease.trial_id == trial.id, Lease.attempt_counted.is_(False)))


def give_back_abandoned_leases(session: Session, robot: RobotIdentity, now: dt.datetime) -> list[int]:
    """A daemon (re)starting its session holds no trial yet: a lease of the robot still active is one its
    previous run never finished (it crashed mid-trial).  Each is failed now, as that daemon would have
    reported, so its trial goes back to the queue at once instead of waiting out its deadline."""
    abandoned = session.scalars(select(Lease.id).where(Lease.robot_id == robot.id, Lease.state == LeaseState.ACTIVE).order_by(Lease.id)).all()
    for lease_id in abandoned:
        record_failure(session, robot, lease_id, "the robot's daemon restarted before it finished this trial", now)
    return list(abandoned)


