"""Robot endpoints: lease a trial, heartbeat, post a result or a failure."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response, status

from server import schemas
from server.api.deps import LeaseId, get_clock, get_db, get_policy, require_robot
from server.service import queue
from server.service.runs import run_kind
from server.service.queue import QueuePolicy
from server.store.db import Database
from server.store.models import Robot

router = APIRouter(prefix="/api/v1/leases", tags=["robots"])


@router.post(
    "",
    response_model=schemas.LeaseGranted,
    responses={204: {"description": "no trial is waiting for a robot of this kind"}},
    summary="Lease the next trial for my kind",
)
def lease_trial(
    robot_id: int = Depends(require_robot),
    db: Database = Depends(get_db),
    policy: QueuePolicy = Depends(get_policy),
    clock=Depends(get_clock),
) -> schemas.LeaseGranted | Response:
    with db.write() as session:
        leased = queue.lease_next_trial(session, session.get(Robot, robot_id), policy, clock())
        if leased is None:
            return Response(status_code=status.HTTP_204_NO_CONTENT)
        rk = run_kind(leased.run)
        return schemas.LeaseGranted(
            lease_id=leased.lease.id,
            trial_id=leased.trial.id,
            run_id=leased.run.id,
            attempt=leased.lease.attempt,
            robot_kind=rk.kind.name,
            kind_options=rk.options,
            genome=rk.genome_value(leased.individual.genome),
            decoded=rk.decode(leased.individual.genome),
            trial_seconds=leased.trial.trial_seconds,
            trial_seed=leased.trial.trial_seed,
            lease_deadline=leased.lease.deadline,
            lease_seconds=policy.lease_seconds,
            heartbeat_seconds=policy.heartbeat_seconds,
        )


@router.post("/{lease_id}/heartbeat", response_model=schemas.HeartbeatAck, summary="Extend my lease")
def heartbeat(
    lease_id: LeaseId,
    body: schemas.Heartbeat,
    robot_id: int = Depends(require_robot),
    db: Database = Depends(get_db),
    policy: QueuePolicy = Depends(get_policy),
    clock=Depends(get_clock),
) -> schemas.HeartbeatAck:
    with db.write() as session:
        lease, abort = queue.heartbeat(session, session.get(Robot, robot_id), lease_id, body.progress, policy, clock())
        return schemas.HeartbeatAck(lease_id=lease.id, lease_deadline=lease.deadline, abort=abort)


@router.post("/{lease_id}/result", response_model=schemas.ResultAck, summary="Post the measured fitness")
def post_result(
    request: Request,
    lease_id: LeaseId,
    body: schemas.TrialResult,
    robot_id: int = Depends(require_robot),
    db: Database = Depends(get_db),
    clock=Depends(get_clock),
) -> schemas.ResultAck:
    now = clock()
    with db.write() as session:
        recorded = queue.record_result(session, session.get(Robot, robot_id), lease_id, body, now)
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


@router.post("/{lease_id}/failure", response_model=schemas.FailureAck, summary="Report that the trial could not be run")
def post_failure(
    lease_id: LeaseId,
    body: schemas.TrialFailure,
    robot_id: int = Depends(require_robot),
    db: Database = Depends(get_db),
    clock=Depends(get_clock),
) -> schemas.FailureAck:
    with db.write() as session:
        lease, trial = queue.record_failure(session, session.get(Robot, robot_id), lease_id, body.reason, clock())
        return schemas.FailureAck(lease_id=lease.id, trial_id=trial.id, trial_state=trial.state.value, recorded_at=lease.ended_at)
