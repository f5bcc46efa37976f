"""Shared FastAPI dependencies: the database handle and bearer-token roles."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Callable

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.service.errors import Forbidden, Unauthenticated
from server.service.queue import QueuePolicy
from server.service.robots import robot_for_token
from server.service.tokens import same_token
from server.settings import Settings
from server.store.db import Database

# Ids are the store's signed 64-bit integers: anything outside is a 422 here,
# before a database driver can fail on it with a 500.
STORE_ID_MAX = 2**63 - 1
RunId = Annotated[int, Path(ge=1, le=STORE_ID_MAX, description="a run's id")]
LeaseId = Annotated[int, Path(ge=1, le=STORE_ID_MAX, description="a lease's id")]
IndividualId = Annotated[int, Path(ge=1, le=STORE_ID_MAX, description="an individual's id")]
GenerationNumber = Annotated[int, Path(ge=0, le=STORE_ID_MAX, description="a generation, from 0")]

bearer = HTTPBearer(auto_error=False, description="operator token, or a robot's own token")


def get_db(request: Request) -> Database:
    return request.app.state.db


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_clock(request: Request) -> Callable[[], dt.datetime]:
    """The server's clock; tests replace it to move time without sleeping."""
    return request.app.state.clock


def get_policy(request: Request) -> QueuePolicy:
    return request.app.state.queue_policy


def _token(credentials: HTTPAuthorizationCredentials | None) -> str:
    if credentials is None or not credentials.credentials:
        raise Unauthenticated("missing bearer token (Authorization: Bearer <token>)")
    return credentials.credentials


def _is_operator(request: Request, token: str) -> bool:
    return same_token(token, request.app.state.operator_token_digest)


def require_operator(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
    token = _token(credentials)
    if _is_operator(request, token):
        return
    with get_db(request).read() as session:
        if robot_for_token(session, token) is not None:
            raise Forbidden("robot tokens cannot use operator endpoints")
    raise Unauthenticated("invalid token")


def require_robot(request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer)) -> int:
    """Returns the id of the robot the token belongs to."""
    token = _token(credentials)
    if _is_operator(request, token):
        raise Forbidden("the operator token cannot act as a robot; register a robot and use its token")
    with get_db(request).read() as session:
        robot = robot_for_token(session, token)
        if robot is None:
            raise Unauthenticated("invalid token")
        return robot.id
