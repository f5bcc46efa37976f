"""Operator endpoints for robots."""

from __future__ import annotations

from fastapi import APIRouter, Depends, status

from server import schemas
from server.api.deps import get_db, require_operator
from server.api.errors import error_responses
from server.service import robots as robot_service
from server.service import views
from server.store.db import Database

router = APIRouter(prefix="/api/v1/robots", tags=["robots"], dependencies=[Depends(require_operator)], responses=error_responses(401, 403))


@router.post("", status_code=status.HTTP_201_CREATED, response_model=schemas.RobotCreated, summary="Register a robot; its token is returned once", responses=error_responses(409, 422))
def register(body: schemas.RobotCreate, db: Database = Depends(get_db)) -> schemas.RobotCreated:
    with db.write() as session:
        robot, token = robot_service.register_robot(session, body.name, body.kind)
        return schemas.RobotCreated(id=robot.id, name=robot.name, kind=robot.kind, token=token)


@router.get("", response_model=list[schemas.RobotView], summary="List robots")
def list_robots(db: Database = Depends(get_db)) -> list[schemas.RobotView]:
    with db.read() as session:
        return [views.robot_view(r) for r in robot_service.list_robots(session)]
