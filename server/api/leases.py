"""Robot endpoints: lease a trial, heartbeat, post a result or a failure."""

from __future__ import annotations

import datetime as dt
import logging
import time
from typing import Annotated

from fastapi import APIRouter, Path, Request, Response, status

from server import schemas
from server.api.deps import ClockDep, DatabaseDep, LeaseId, PolicyDep, RobotTokenDep, authenticated_robot
from server.api.errors import error_responses
from server.service import queue
from server.service import expiry, results
from server.service import robots as robot_service
from server.service.errors import Forbidden
from server.service.queue import QueuePolicy
from server.service.robots import RobotIdentity, end_daemon_session, hold_daemon_session, robot_name, touch_daemon_session
from server.store.states import RobotClass
from server.store.db import Database

log = logging.getLogger(__name__)
router = APIRouter(prefix="/api/v1/leases", tags=["robots"], responses=error_responses(401, 403))

# A lease's own routes: no such lease, one that ended or was taken over, a bad id or body.
ON_A_LEASE = error_responses(404, 409, 422)


@router.post(
    "",
    response_model=schemas.LeaseGranted,
    responses={
        200: {"links": {name: {"operationId": name, "parameters": {"lease_id": "$response.body#/lease_id"}} for name in ("heartbeat", "post_result", "post_failure")}},
        204: {
            "description": "no trial is waiting for a robot of this kind; with Retry-After (seconds), a run of its kind is being bred "
            "and its next trials are coming, or other robots' trials of a run it may serve are in flight (a generation barrier): ask again then",
            "headers": {"Retry-After": {"description": "seconds until a trial is likely (only while a run of the robot's kind is being bred, or waits for other robots' trials)", "schema": {"type": "integer"}}},
        },
        **error_responses(409, 422),
    },
    summary="Lease the next trial for my kind",
)
def lease_trial(
    request: Request,
    token: RobotTokenDep,
    db: DatabaseDep,
    policy: PolicyDep,
    clock: ClockDep,
    declared: schemas.LeaseRequest | None = None,
) -> schemas.LeaseGranted | Response:
    """A robot's own token only (the operator's gets 403). The trial comes with its genome, length and seed, a lease deadline, and how often to
    heartbeat. While a run of the robot's kind is being bred, the request waits up to 2 s for its next trials. 204 when no trial of a running
    run is waiting for this robot (its kind, and the run's class and robot restrictions), with Retry-After while one is still being bred or waits for other robots' trials; 403 when
    the declared backend is a simulator and the robot hardware, or the other way round; 409 when another daemon session holds the robot.
    """
    conductor = request.app.state.conductor
    leased, coming, kind, in_flight = _lease_once(declared, token, db, policy, clock)
    # A run of this kind is being bred: its next trials come within moments, so the
    # request waits for them (a long poll, up to LEASE_WAIT_SECONDS) rather than
    # sending the robot away for a whole idle poll.  Robots with a trial queued
    # for them never get here.
    waited_until = time.monotonic() + LEASE_WAIT_SECONDS
    while leased is None and coming and (left := waited_until - time.monotonic()) > 0:
        conductor.wait_for_conducting(min(left, CROSS_SERVER_POLL_SECONDS))  # another server's conductor notifies no one here
        # Asked on a read first: eight waiting robots each taking the write lock after every
        # conducting would queue the result requests (and the conductor) behind them.
        with db.read() as session:
            queued, coming = queue.trial_queued(session, kind), queue.trial_coming(session, kind)
        if queued:
            leased, coming, kind, in_flight = _lease_once(declared, token, db, policy, clock)
    if leased is None:
        # Retry-After: still being bred, so ask again in a second rather than at an idle poll's pace; or at a
        # generation barrier, where other robots' trials breed the next batch (issue 28: a robot there is not idle).
        hint = "1" if coming else str(IN_FLIGHT_RETRY_SECONDS) if in_flight else None
        return Response(status_code=status.HTTP_204_NO_CONTENT, headers={"Retry-After": hint} if hint else None)
    rk = leased.run_kind  # decoding needs no transaction: the write lock is already free
    return schemas.LeaseGranted(
        lease_id=leased.lease_id,
        trial_id=leased.trial_id,
        run_id=leased.run_id,
        attempt=leased.attempt,
        robot_kind=rk.kind.name,
        kind_options=rk.options,
        genome=rk.genome_value(leased.genome),
        decoded=rk.decode(leased.genome),
        trial_seconds=leased.trial_seconds,
        trial_seed=leased.trial_seed,
        lease_deadline=leased.deadline,
        lease_seconds=policy.lease_seconds,
        heartbeat_seconds=policy.heartbeat_seconds,
        start_pose=schemas.StartPose.model_validate(leased.start_pose),
        start_mark=None if leased.start_mark is None else schemas.PoseMarkView(**leased.start_mark.as_dict()),
    )


def _lease_once(
    declared: schemas.LeaseRequest | None, token: str, db: Database, policy: QueuePolicy, clock
) -> tuple[queue.LeasedTrial | None, bool, str, bool]:
    """One try at a lease, in its own transaction: the trial, or None and whether one is coming; the robot's kind; and
    (when none is coming) whether other robots' trials of a run it may serve are in flight."""
    try:
        with db.write() as session:
            now = clock()  # once this server's writers have let us in: a deadline does not shrink by the wait
            robot = authenticated_robot(session, token, now)
            if declared is not None:
                check_backend_class(robot, declared)
            hold_daemon_session(session, robot, declared.session if declared else None, declared.host if declared else None, now, policy.lease_seconds)
            leased = queue.lease_next_trial(session, robot, policy, now, served_by=db.server_name, declared=declared)
            coming = leased is None and queue.trial_coming(session, robot.kind)
            in_flight = leased is None and not coming and queue.trials_in_flight(session, robot, now)
            return leased, coming, robot.kind, in_flight
    except BackendRefused as refusal:
        record_refusal(db, refusal, clock)
        raise


# How long a lease request waits for a run being bred (see lease_trial), and how often it looks meanwhile.
LEASE_WAIT_SECONDS = 2.0
CROSS_SERVER_POLL_SECONDS = 0.25
# At a generation barrier the next batch waits for trials tens of seconds long: no need to ask every second.
IN_FLIGHT_RETRY_SECONDS = 2


class BackendRefused(Forbidden):
    """A daemon whose backend is of the other class than its robot: refused, and the refusal recorded on the robot (record_refusal)."""

    def __init__(self, message: str, robot_id: int) -> None:
        super().__init__(message)
        self.robot_id = robot_id


def record_refusal(db: Database, refusal: BackendRefused, clock) -> None:
    """In a transaction of its own: the refused request's rolled back, and with it the robot's mark of contact.

    Best effort: a store too busy to record it must not turn the daemon's 403, and its reason, into a 500.
    """
    try:
        with db.write() as session:
            robot_service.record_refusal(session, refusal.robot_id, str(refusal), clock())
    except Exception:  # noqa: BLE001 - logged; the refusal itself still reaches the daemon
        log.exception("could not record robot %d's refusal", refusal.robot_id)


def check_backend_class(robot: RobotIdentity, declared: schemas.LeaseRequest) -> None:
    """A daemon measures only for a robot of its own class (issue 14): a simulator's for a simulated robot, a hardware
    backend's for a hardware robot, and one whose firmware answer came from evohil's emulator for an emulated robot (issue 28)."""
    if declared.simulated is None:  # a daemon from before issue 14 declares nothing
        return
    backend = declared.backend or "this daemon's backend"
    registered = robot.robot_class
    if declared.simulated:
        if registered == RobotClass.SIMULATED:
            return
        stored_as = "real measurements" if registered == RobotClass.HARDWARE else "the emulator's"
        raise BackendRefused(
            f"this token's robot is registered as {registered.value}, and {backend} is a simulator: its numbers would be stored as {stored_as}. "
            "Start the daemon with the robot's own backend (e.g. --backend rcx), or register a simulated robot (evohil robot register --class simulated)",
            robot.id,
        )
    if registered == RobotClass.SIMULATED:
        raise BackendRefused(
            f"this token's robot is registered as simulated, and {backend} drives real hardware or an emulator: register the robot "
            "with --class hardware (a real one) or --class emulated (evohil sim rcx / sim asguard) and use its token",
            robot.id,
        )
    if declared.firmware is None:  # not connected yet: what answers is not known, and is checked with the lease requests
        return
    if declared.emulated and registered == RobotClass.HARDWARE:
        raise BackendRefused(
            f"this token's robot is registered as hardware, and {backend} is talking to evohil's emulator ({declared.firmware}): its trials "
            "would be stored as hardware trials. Register an emulated robot (evohil robot register NAME --class emulated) and use its token",
            robot.id,
        )
    if not declared.emulated and registered == RobotClass.EMULATED:
        raise BackendRefused(
            f"this token's robot is registered as emulated, and {backend} is talking to a real robot ({declared.firmware}): "
            "register the hardware robot (evohil robot register NAME) and use its token",
            robot.id,
        )


@router.post("/{lease_id}/heartbeat", response_model=schemas.HeartbeatAck, summary="Extend my lease", responses=ON_A_LEASE)
def heartbeat(
    lease_id: LeaseId,
    body: schemas.Heartbeat,
    token: RobotTokenDep,
    db: DatabaseDep,
    policy: PolicyDep,
    clock: ClockDep,
) -> schemas.HeartbeatAck:
    """A robot's own token, on its own lease only (403 for another robot's). Moves the deadline a lease period on and stores progress if sent;
    abort true means the run was cancelled (never for a re-measurement its operator asked for, POST /api/v1/runs/{run_id}/remeasure), placed true that the operator confirmed the start pose. 404 no such lease; 409 a lease that
    expired or ended, which can no longer be extended.
    """
    with db.write(durable=False) as session:  # a lost heartbeat only shortens the lease
        now = clock()
        robot = authenticated_robot(session, token, now)
        extended = queue.heartbeat(session, robot, lease_id, body.progress, policy, now, served_by=db.server_name)
        touch_daemon_session(session, robot.id, extended.deadline)
    return schemas.HeartbeatAck(lease_id=lease_id, lease_deadline=extended.deadline, abort=extended.abort, placed=extended.placed)


@router.post("/{lease_id}/result", response_model=schemas.ResultAck, summary="Post the measured fitness", responses=ON_A_LEASE)
def post_result(
    request: Request,
    lease_id: LeaseId,
    body: schemas.TrialResult,
    token: RobotTokenDep,
    db: DatabaseDep,
    policy: PolicyDep,
    clock: ClockDep,
) -> schemas.ResultAck:
    """A robot's own token, on its own lease only (403 for another robot's). Posting the same result again answers the same and stores it once.
    A result on an expired lease still counts (late true) while nobody has taken the trial over; 409 when someone has, when the lease
    already has a different result or was reported failed, or when a failed trial's late result would overrun the run's real-trial budget.
    404 no such lease; 422 a fitness outside the run's kind's range.
    """
    with db.write() as session:
        now = clock()
        robot = authenticated_robot(session, token, now)
        recorded = results.record_result(session, robot, lease_id, body, now)
        touch_daemon_session(session, robot.id, now + dt.timedelta(seconds=policy.lease_seconds))
        if not recorded.repeated:  # a re-post of the same result is not a second trial
            request.app.state.metrics.trial_seconds.observe(max(0.0, (now - recorded.lease.granted_at).total_seconds()))
        return schemas.ResultAck(
            lease_id=recorded.lease.id,
            trial_id=recorded.trial.id,
            state=recorded.trial.state.value,
            fitness=recorded.trial.fitness,
            late=recorded.late,
            recorded_at=recorded.lease.ended_at,
        )


@router.post("/{lease_id}/failure", response_model=schemas.FailureAck, summary="Report that the trial could not be run", responses=ON_A_LEASE)
def post_failure(
    lease_id: LeaseId,
    body: schemas.TrialFailure,
    token: RobotTokenDep,
    db: DatabaseDep,
    policy: PolicyDep,
    clock: ClockDep,
) -> schemas.FailureAck:
    """A robot's own token, on its own lease only (403 for another robot's). The trial goes back to the queue for another attempt, is failed
    once it has used up its attempts, or is cancelled if its run has ended (an operator's re-measurement goes back to the queue even then, unless the run was cancelled). Reporting the same reason again answers the same; 409 a lease
    that expired, has a result, or was reported failed with another reason. 404 no such lease.
    """
    with db.write() as session:
        now = clock()
        robot = authenticated_robot(session, token, now)
        lease, trial = results.record_failure(session, robot, lease_id, body.reason, now, started=body.started)
        touch_daemon_session(session, robot.id, now + dt.timedelta(seconds=policy.lease_seconds))
        return schemas.FailureAck(lease_id=lease.id, trial_id=trial.id, trial_state=trial.state.value, recorded_at=lease.ended_at)


sessions = APIRouter(prefix="/api/v1/sessions", tags=["robots"], responses=error_responses(401, 403))


@sessions.post(
    "",
    response_model=schemas.SessionHeld,
    responses=error_responses(409, 422),
    summary="Claim my robot for this daemon session",
    description="A daemon calls this when it starts, before it opens its robot's port: a second daemon for the robot gets 409 before it can "
    "disturb a trial, and one whose backend is of the other class than the robot gets 403. Leases of the robot still active from this "
    "daemon's previous run (it crashed mid-trial) are failed, so their trials are queued again at once. Lease requests, heartbeats and "
    "reports extend the session.",
)
def claim_session(
    claim: schemas.SessionClaim,
    token: RobotTokenDep,
    db: DatabaseDep,
    policy: PolicyDep,
    clock: ClockDep,
) -> schemas.SessionHeld:
    try:
        with db.write() as transaction:
            now = clock()
            robot = authenticated_robot(transaction, token, now)
            check_backend_class(robot, claim)
            hold_daemon_session(transaction, robot, claim.session, claim.host, now, policy.lease_seconds)
            given_back = results.give_back_abandoned_leases(transaction, robot, now) if claim.starting else []
            name = robot_name(transaction, robot.id)
    except BackendRefused as refusal:
        record_refusal(db, refusal, clock)
        raise
    return schemas.SessionHeld(
        session=claim.session,
        robot=name,
        kind=robot.kind,
        expires_at=now + dt.timedelta(seconds=policy.lease_seconds),
        lease_seconds=policy.lease_seconds,
        leases_given_back=given_back,
    )


@sessions.delete(
    "/{session}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=error_responses(422),
    summary="End my daemon session",
    description="A daemon that shuts down ends its session, so another daemon may drive the robot at once. "
    "Ending a session the robot does not hold (any more) changes nothing and answers the same.",
)
def end_session(
    # Not "{session_id}": ending a session that is not (or no longer) held is not a 404, it changes nothing.
    session: Annotated[str, Path(pattern=schemas.SESSION_ID_PATTERN, description="the daemon's session id, as its lease requests send it")],
    token: RobotTokenDep,
    db: DatabaseDep,
    clock: ClockDep,
) -> Response:
    with db.write() as transaction:
        now = clock()
        robot = authenticated_robot(transaction, token, now)
        if end_daemon_session(transaction, robot, session):
            # Its trials in flight go back to the queue now: a daemon restarted with this
            # session is not refused on account of a lease nobody measures any more.
            expiry.hand_back_leases(transaction, robot.id, now, "the robot's daemon ended its session with the trial in flight")
    return Response(status_code=status.HTTP_204_NO_CONTENT)
