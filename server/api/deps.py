"""Shared FastAPI dependencies: the database handle and bearer-token roles."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Callable, Literal

from fastapi import Depends, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param
from sqlalchemy.orm import Session

from server.service.errors import Forbidden, Unauthenticated
from server.service.queue import QueuePolicy
from server.service.robots import RobotIdentity, authenticate_robot, robot_for_token
from server.service.tokens import same_token
from server.settings import Settings
from server.store.db import Database

# Ids, generations and indices are INTEGER columns: signed 32-bit on
# PostgreSQL (64-bit on SQLite), so the range both stores hold.  Anything
# outside is a 422 here, before a database driver fails on it with a 500
# (psycopg's NumericValueOutOfRange, SQLite's OverflowError above 2**63 - 1).
STORE_ID_MAX = 2**31 - 1
RunId = Annotated[int, Path(ge=1, le=STORE_ID_MAX, description="a run's id")]
LeaseId = Annotated[int, Path(ge=1, le=STORE_ID_MAX, description="a lease's id")]
IndividualId = Annotated[int, Path(ge=1, le=STORE_ID_MAX, description="an individual's id")]
GenerationNumber = Annotated[int, Path(ge=0, le=STORE_ID_MAX, description="a generation, from 0")]

bearer = HTTPBearer(auto_error=False, description="operator token, or a robot's own token")
# The Authorization header's bearer credentials, or None without one (the roles below refuse that).
BearerCredentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


# The dependencies below only read the app's state or the request's header, so
# they are ``async``: FastAPI runs a plain ``def`` dependency in the thread
# pool, one thread hop each, and a robot request had five of them.


async def get_db(request: Request) -> Database:
    return request.app.state.db


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_clock(request: Request) -> Callable[[], dt.datetime]:
    """The server's clock; tests replace it to move time without sleeping."""
    return request.app.state.clock


async def get_policy(request: Request) -> QueuePolicy:
    return request.app.state.queue_policy


# Route parameters for the dependencies above, so a signature says ``db: DatabaseDep``
# rather than repeating ``db: Database = Depends(get_db)``.
DatabaseDep = Annotated[Database, Depends(get_db)]
"""The app's database handle."""
SettingsDep = Annotated[Settings, Depends(get_settings)]
"""The server's settings."""
ClockDep = Annotated[Callable[[], dt.datetime], Depends(get_clock)]
"""The server's clock, called for "now"."""
PolicyDep = Annotated[QueuePolicy, Depends(get_policy)]
"""The queue's lease and heartbeat policy."""


MISSING_TOKEN = "missing bearer token (Authorization: Bearer <token>)"
# GET /api/v1/runs and /robots: leave the archived out (the default list), list them too, or only them.
ArchivedFilter = Annotated[
    Literal["exclude", "include", "only"], Query(description="exclude: those not archived (the default list); include: all; only: the archived")
]

OPERATOR_AS_ROBOT = "the operator token cannot act as a robot; register a robot and use its token"


def _token(credentials: HTTPAuthorizationCredentials | None) -> str:
    if credentials is None or not credentials.credentials:
        raise Unauthenticated(MISSING_TOKEN)
    return credentials.credentials


def _is_operator(request: Request, token: str) -> bool:
    return same_token(token, request.app.state.operator_token_digest)


def _refuse_non_operator(request: Request, token: str) -> None:
    with request.app.state.db.read() as session:
        if robot_for_token(session, token) is not None:
            raise Forbidden("robot tokens cannot use operator endpoints")
    raise Unauthenticated("invalid token")


async def require_operator(request: Request, credentials: BearerCredentials) -> None:
    token = _token(credentials)
    if _is_operator(request, token):
        return
    # Only a refusal reads the store (to tell a robot's token from nobody's), in the thread pool.
    await run_in_threadpool(_refuse_non_operator, request, token)


async def robot_token(request: Request, credentials: BearerCredentials) -> str:
    """A bearer token that may be a robot's; the endpoint looks it up inside its own transaction.

    (server/service/robots.authenticate_robot: once per request, in the same
    write transaction as the lease, heartbeat or result it authorises.)
    """
    token = _token(credentials)
    if _is_operator(request, token):
        raise Forbidden(OPERATOR_AS_ROBOT)
    return token


RobotTokenDep = Annotated[str, Depends(robot_token)]
"""A robot's bearer token (the operator's is refused with 403), not yet looked up: see robot_token."""


def robot_request_refusal(request: Request) -> Exception | None:
    """Why a request to a robot endpoint would be refused for its token, or None if the token is a robot's.

    A robot endpoint looks its token up inside its transaction, after FastAPI
    has validated the body; so when validation fails, this is asked first,
    and a bad token still gets its 401 (or 403) before a bad body's 422.
    """
    scheme, token = get_authorization_scheme_param(request.headers.get("authorization"))  # as HTTPBearer reads it
    if scheme.lower() != "bearer" or not token:
        return Unauthenticated(MISSING_TOKEN)
    if _is_operator(request, token):
        return Forbidden(OPERATOR_AS_ROBOT)
    with request.app.state.db.read() as session:
        return None if robot_for_token(session, token) is not None else Unauthenticated("invalid token")


def authenticated_robot(session: Session, token: str, now: dt.datetime) -> RobotIdentity:
    robot = authenticate_robot(session, token, now)
    if robot is None:
        raise Unauthenticated("invalid token")
    return robot


# A page of a listing, GitHub's way: the body stays a list, and a Link header
# names the next page while there is one (individuals, trials, events, a robot's trials).
NEXT_PAGE = {"Link": {"description": 'the next page, `<URL>; rel="next"`, while there is one', "schema": {"type": "string"}}}


def link_next_page(request: Request, response: Response, limit: int, cursor: int) -> None:
    """Point the Link header at the page after ``cursor``; the request's other query parameters (raw, order, robot) stay."""
    following = request.url.include_query_params(limit=limit, cursor=cursor)
    response.headers["Link"] = f'<{following}>; rel="next"'
