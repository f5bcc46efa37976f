"""Robot registration and token look-up."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.service.errors import Conflict
from server.service.tokens import hash_token, new_robot_token
from server.store.models import Robot


def register_robot(session: Session, name: str, kind: str) -> tuple[Robot, str]:
    """Returns the robot and its token; only the token's hash is stored."""
    if session.scalar(select(Robot.id).where(Robot.name == name)) is not None:
        raise Conflict(f"a robot named {name!r} is already registered")
    token = new_robot_token()
    robot = Robot(name=name, kind=kind, token_hash=hash_token(token))
    session.add(robot)
    session.flush()
    return robot, token


def robot_for_token(session: Session, token: str) -> Robot | None:
    return session.scalar(select(Robot).where(Robot.token_hash == hash_token(token)))


def list_robots(session: Session) -> list[Robot]:
    return list(session.scalars(select(Robot).order_by(Robot.id)).all())
