"""Operator endpoints for robots: register, list the fleet, revoke, archive, rotate a token."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Request, Response, status

from server import schemas
from server.api.deps import STORE_ID_MAX, ArchivedFilter, ClockDep, DatabaseDep, link_next_page, require_operator
from server.api.errors import error_responses
from server.service import queue
from server.service import robots as robot_service
from server.service import tables
from server.store.states import RobotClass

router = APIRouter(prefix="/api/v1/robots", tags=["robots"], dependencies=[Depends(require_operator)], responses=error_responses(401, 403))

RobotNameInPath = Annotated[str, Path(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9._-]+$", description="the robot's name")]
ON_A_ROBOT = error_responses(404, 422)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=schemas.RobotCreated, summary="Register a robot; its token is returned once", responses=error_responses(409, 422))
def register(body: schemas.RobotCreate, db: DatabaseDep) -> schemas.RobotCreated:
    """Operator token only. The server keeps only the token's hash, so save the token now: it cannot be shown again (rotate-token makes a new
    one). 409 when a robot of that name exists already; 422 an invalid name, kind or class.
    """
    with db.write() as session:
        robot, token = robot_service.register_robot(session, body.name, body.kind, RobotClass(body.robot_class))
        return schemas.RobotCreated(id=robot.id, name=robot.name, kind=robot.kind, robot_class=robot.robot_class.value, token=token)


@router.get("", response_model=list[schemas.RobotView], summary="The fleet: each robot's class, kind, last contact and how its leases ended")
def list_robots(
    db: DatabaseDep,
    clock: ClockDep,
    archived: ArchivedFilter = "exclude",
) -> list[schemas.RobotView]:
    """Operator token only. Every registered robot not archived, revoked ones included, with counts of its results, reported failures and
    expired leases, and its last refusal; a daemon session shows only while it lasts.
    """
    with db.read() as session:
        outcomes, now = robot_service.lease_outcomes(session), clock()
        return [tables.robot_view(r, outcomes.get(r.id, {}), now) for r in robot_service.list_robots(session, archived)]


@router.get(
    "/{name}/trials",
    response_model=list[schemas.TrialRecord],
    summary="One robot's attempts over all runs, newest first, with their provenance and outcome",
    description="What this robot measured lately and how each lease ended: the per-robot view of the page. Older pages follow the Link header.",
    responses={**ON_A_ROBOT, 200: {"headers": {"Link": {"description": 'the next (older) page, `<URL>; rel="next"`, while there is one', "schema": {"type": "string"}}}}},
)
def robot_trials(
    request: Request,
    response: Response,
    name: RobotNameInPath,
    db: DatabaseDep,
    limit: int = Query(50, ge=1, le=1000, description="attempts a page, at most 1000"),
    cursor: int | None = Query(None, ge=0, le=STORE_ID_MAX, description="the lease id a page starts before (from the Link header)"),
) -> list[schemas.TrialRecord]:
    with db.read() as session:
        robot_service.robot_named(session, name)  # 404 for a robot that does not exist, not an empty list
        page, more = tables.trial_records(session, None, limit=limit, after_lease_id=cursor, robot_name=name, newest_first=True)
    if more:
        link_next_page(request, response, limit, page[-1].lease_id)
    return page


@router.post("/{name}/revoke", response_model=schemas.RobotView, summary="Revoke a robot: its token stops working at once", responses=ON_A_ROBOT)
def revoke(name: RobotNameInPath, db: DatabaseDep, clock: ClockDep) -> schemas.RobotView:
    """Operator token only. Its leases in flight expire as any silent robot's do, and calibration trials queued for it alone are cancelled.
    Revoking a revoked robot changes nothing; 404 no such robot.
    """
    return _changed(db, clock, lambda session, now: robot_service.revoke_robot(session, name, now))


@router.post("/{name}/archive", response_model=schemas.RobotView, summary="Archive a robot: revoked, and off the default fleet list", responses=ON_A_ROBOT)
def archive_robot(name: RobotNameInPath, db: DatabaseDep, clock: ClockDep) -> schemas.RobotView:
    """Operator token only. The robot is revoked (as POST …/revoke does) and GET /api/v1/robots no longer lists it (``?archived=include``
    does); its trials and their provenance stay. Archiving an archived robot answers the same; 404 no such robot.
    """
    return _changed(db, clock, lambda session, now: robot_service.archive_robot(session, name, True, now))


@router.post("/{name}/unarchive", response_model=schemas.RobotView, summary="Put an archived robot back on the fleet list (it stays revoked)", responses=ON_A_ROBOT)
def unarchive_robot(name: RobotNameInPath, db: DatabaseDep, clock: ClockDep) -> schemas.RobotView:
    """Operator token only. It stays revoked: register a new robot to measure with it again. 404 no such robot."""
    return _changed(db, clock, lambda session, now: robot_service.archive_robot(session, name, False, now))


def _changed(db: DatabaseDep, clock: ClockDep, change) -> schemas.RobotView:
    """A change to one robot in a write transaction, answered with the robot as GET /api/v1/robots shows it."""
    with db.write() as session:
        now = clock()
        robot = change(session, now)
        return tables.robot_view(robot, robot_service.lease_outcomes(session).get(robot.id, {}), now)


@router.post(
    "/{name}/rotate-token",
    response_model=schemas.RobotTokenRotated,
    summary="A new token for a robot, returned once; the old one stops working at once",
    responses={**ON_A_ROBOT, **error_responses(409)},
)
def rotate_token(name: RobotNameInPath, db: DatabaseDep) -> schemas.RobotTokenRotated:
    """Operator token only. Only the token changes: the robot keeps its name, kind and history, and a daemon still using the old token gets 401
    from now on. 404 no such robot; 409 a revoked robot (it stays revoked: register a new one).
    """
    with db.write() as session:
        robot, token = robot_service.rotate_token(session, name)
        return schemas.RobotTokenRotated(name=robot.name, token=token)


@router.post(
    "/{name}/placed",
    response_model=schemas.RobotPlaced,
    summary="Confirm the robot is placed for its trial",
    description="For a run whose start_pose policy is operator: the robot's daemon waits, heartbeating, until this is called, and then starts the trial. "
    "409 when the robot holds no trial (or, with lease_id, not that one any more), its trial's run does not wait for placement, "
    "or its daemon has not said yet that it waits.",
    responses={**ON_A_ROBOT, **error_responses(409)},
)
def placed(
    name: RobotNameInPath,
    db: DatabaseDep,
    clock: ClockDep,
    body: schemas.PlacementConfirmation | None = None,
) -> schemas.RobotPlaced:
    with db.write() as session:
        lease, run_id = queue.confirm_placed(session, name, clock(), body.lease_id if body else None)
        return schemas.RobotPlaced(name=name, lease_id=lease.id, trial_id=lease.trial_id, run_id=run_id, placed_at=lease.placed_at)
