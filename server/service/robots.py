"""Robot registration, token look-up, and the fleet: list, revoke, rotate a token."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from sqlalchemy import and_, bindparam, case, exists, func, or_, select, update
from sqlalchemy.orm import Session

from server import events
from server.service.errors import Conflict, NotFound
from server.service.runs import drop_trials_pinned_to
from server.service.tokens import hash_token, new_robot_token
from server.store.models import Lease, Robot
from server.store.states import LeaseState, RobotClass


def register_robot(session: Session, name: str, kind: str, robot_class: RobotClass = RobotClass.HARDWARE) -> tuple[Robot, str]:
    """Returns the robot and its token; only the token's hash is stored."""
    existing = session.execute(select(Robot.id, Robot.archived_at).where(Robot.name == name)).first()
    if existing is not None:
        raise Conflict(f"a robot named {name!r} is already registered" + (" (archived: `evohil robot list --archived only` shows it)" if existing.archived_at else ""))
    token = new_robot_token()
    robot = Robot(name=name, kind=kind, token_hash=hash_token(token), robot_class=robot_class)
    session.add(robot)
    session.flush()
    events.pending(session, "robot-registered", robot_id=robot.id, robot=name, kind=kind, robot_class=robot_class.value)
    return robot, token


def robot_name(session: Session, robot_id: int) -> str:
    return session.scalar(select(Robot.name).where(Robot.id == robot_id))


def robot_named(session: Session, name: str) -> Robot:
    robot = session.scalar(select(Robot).where(Robot.name == name))
    if robot is None:
        raise NotFound(f"no robot named {name!r}")
    return robot


def revoke_robot(session: Session, name: str, now: dt.datetime) -> Robot:
    """Its token stops working at once; its leases in flight expire as any silent robot's do."""
    robot = robot_named(session, name)
    if robot.revoked_at is None:
        robot.revoked_at = now
        events.pending(session, "robot-revoked", robot_id=robot.id, robot=name)
        session.flush()  # revoked before the runs move on: their capacity no longer counts it
        drop_trials_pinned_to(session, robot.id)
    return robot


def archive_robot(session: Session, name: str, archived: bool, now: dt.datetime) -> Robot:
    """Take a robot off the default fleet list, revoking it (archived=False lists it again; it stays revoked).  Idempotent."""
    robot = revoke_robot(session, name, now) if archived else robot_named(session, name)
    if archived != (robot.archived_at is not None):
        robot.archived_at = now if archived else None
        events.pending(session, "robot-archived" if archived else "robot-unarchived", robot_id=robot.id, robot=name)
    return robot


def record_refusal(session: Session, robot_id: int, reason: str, now: dt.datetime) -> None:
    """A refused daemon's robot shows when and why it was refused, not "never seen" (its request's own transaction rolled back)."""
    session.execute(update(Robot).where(Robot.id == robot_id).values(last_refused_at=now, last_refusal=reason[:1000]))


def rotate_token(session: Session, name: str) -> tuple[Robot, str]:
    """A new token for the robot; the old one stops working at once.  A revoked robot stays revoked."""
    robot = robot_named(session, name)
    if robot.revoked_at is not None:
        raise Conflict(f"robot {name!r} is revoked; register a new robot instead")
    token = new_robot_token()
    robot.token_hash = hash_token(token)
    return robot, token


@dataclass(frozen=True)
class RobotIdentity:
    """Who is asking, as the queue needs it: a robot's id, kind and class (no ORM object to load or flush)."""

    id: int
    kind: str
    robot_class: RobotClass = RobotClass.HARDWARE


_ROBOTS = Robot.__table__
# Built once (see the hot-path note in server/service/queue.py).
_SEEN = bindparam("p_now", type_=_ROBOTS.c.last_seen_at.type)
# Set once, in the same statement: RETURNING tells whether this contact was the first.
_FIRST_SEEN = func.coalesce(_ROBOTS.c.first_seen_at, _SEEN)
_SEEN_RETURNS = (_ROBOTS.c.id, _ROBOTS.c.kind, _ROBOTS.c.robot_class, _ROBOTS.c.name, _ROBOTS.c.first_seen_at, _ROBOTS.c.last_seen_at)
_SEEN_BY_TOKEN = (
    update(_ROBOTS)
    .where(_ROBOTS.c.token_hash == bindparam("p_token_hash", type_=_ROBOTS.c.token_hash.type), _ROBOTS.c.revoked_at.is_(None))
    .values(last_seen_at=_SEEN, first_seen_at=_FIRST_SEEN)
    .returning(*_SEEN_RETURNS)
)
_SEEN_BY_ID = (
    update(_ROBOTS)
    .where(_ROBOTS.c.id == bindparam("p_robot_id", type_=_ROBOTS.c.id.type))
    .values(last_seen_at=_SEEN, first_seen_at=_FIRST_SEEN)
    .returning(*_SEEN_RETURNS)
)


def _mark_seen(session: Session, statement, params: dict) -> RobotIdentity | None:
    row = session.execute(statement, params).one_or_none()
    if row is None:
        return None
    # Both set to now by this statement: the robot's first contact (or, with a clock that stands still, as the
    # tests' fake one does, any contact at that same instant; a real clock has moved on by the next request).
    if row.first_seen_at == row.last_seen_at:
        events.pending(session, "robot-first-seen", robot=row.name, robot_id=row.id, kind=row.kind, robot_class=RobotClass(row.robot_class).value)
    return RobotIdentity(row.id, row.kind, RobotClass(row.robot_class))


def authenticate_robot(session: Session, token: str, now: dt.datetime) -> RobotIdentity | None:
    """The robot a token belongs to, marked as seen now; None for a token nobody holds.

    One indexed UPDATE ... RETURNING inside the request's own write
    transaction: the token is looked up once per request, and when the
    request fails, the rollback takes "seen" back with everything else.
    """
    return _mark_seen(session, _SEEN_BY_TOKEN, {"p_token_hash": hash_token(token), "p_now": now})


def mark_robot_seen(session: Session, robot_id: int, now: dt.datetime) -> RobotIdentity:
    """The same for a robot the server drives itself (server/service/local_robot.py), which has no token to show."""
    identity = _mark_seen(session, _SEEN_BY_ID, {"p_robot_id": robot_id, "p_now": now})
    if identity is None:
        raise LookupError(f"robot {robot_id} does not exist")
    return identity


def robot_for_token(session: Session, token: str) -> Robot | None:
    return session.scalar(select(Robot).where(Robot.token_hash == hash_token(token), Robot.revoked_at.is_(None)))


def list_robots(session: Session, archived: str = "exclude") -> list[Robot]:
    """In registration order; ``archived``: exclude (the default list), include or only the archived robots."""
    return list(session.scalars(archived_filter(select(Robot).order_by(Robot.id), Robot.archived_at, archived)).all())


def archived_filter(query, archived_at, archived: str):
    """``archived``: exclude (the default lists), include, or only the rows whose ``archived_at`` is set."""
    if archived == "exclude":
        return query.where(archived_at.is_(None))
    if archived == "only":
        return query.where(archived_at.is_not(None))
    return query


def lease_outcomes(session: Session) -> dict[int, dict[LeaseState, int]]:
    """Per robot, its leases by how they ended (completed: a result; failed: a failure it reported; expired: it went silent)."""
    counts: dict[int, dict[LeaseState, int]] = {}
    for robot_id, state, count in session.execute(select(Lease.robot_id, Lease.state, func.count()).group_by(Lease.robot_id, Lease.state)):
        counts.setdefault(robot_id, {})[LeaseState(state)] = count
    return counts


# ---- one daemon session per robot (issue 14) -------------------------------------------
#
# A daemon names its session (a random id it keeps for as long as it runs, and
# across a restart on the same PC: robot_clients/session.py).  A robot's
# session is held while its daemon keeps talking to the server: every lease
# request, heartbeat, result and failure report moves its expiry a lease
# period on (touch_daemon_session), and a lease in flight holds it too.  A
# second session is refused until the first ends cleanly
# (DELETE /api/v1/sessions/{session}) or lapses.

_SESSION_ID = bindparam("p_session_id", type_=_ROBOTS.c.session_id.type)
_SESSION_NOW = bindparam("p_now", type_=_ROBOTS.c.session_expires_at.type)
_SESSION_EXPIRES = bindparam("p_expires", type_=_ROBOTS.c.session_expires_at.type)
_LEASES = Lease.__table__
_LEASE_IN_FLIGHT = exists().where(
    _LEASES.c.robot_id == _ROBOTS.c.id, _LEASES.c.state == LeaseState.ACTIVE, _LEASES.c.deadline >= _SESSION_NOW
)
_HELD = and_(_ROBOTS.c.session_id.is_not(None), or_(_ROBOTS.c.session_expires_at >= _SESSION_NOW, _LEASE_IN_FLIGHT))
_CLAIM_SESSION = (
    update(_ROBOTS)
    # Free: no live session, and no lease in flight either (a daemon from before
    # sessions mid-trial, or one that ended its session with a trial still running).
    .where(_ROBOTS.c.id == bindparam("p_robot_id"), or_(_ROBOTS.c.session_id == _SESSION_ID, and_(~_HELD, ~_LEASE_IN_FLIGHT)))
    .values(
        session_id=_SESSION_ID,
        session_host=bindparam("p_host", type_=_ROBOTS.c.session_host.type),
        # SET sees the row as it was: a session that goes on keeps its start.
        session_started_at=case((_ROBOTS.c.session_id == _SESSION_ID, _ROBOTS.c.session_started_at), else_=_SESSION_NOW),
        session_expires_at=_SESSION_EXPIRES,
    )
    .returning(_ROBOTS.c.id, _ROBOTS.c.session_started_at)
)
_SESSION_HELD = select(_ROBOTS.c.id).where(_ROBOTS.c.id == bindparam("p_robot_id"), _HELD)
_TOUCH_SESSION = (
    update(_ROBOTS)
    .where(_ROBOTS.c.id == bindparam("p_robot_id"), _ROBOTS.c.session_id.is_not(None), _ROBOTS.c.session_expires_at < _SESSION_EXPIRES)
    .values(session_expires_at=_SESSION_EXPIRES)
)
_END_SESSION = (
    update(_ROBOTS)
    .where(_ROBOTS.c.id == bindparam("p_robot_id"), _ROBOTS.c.session_id == _SESSION_ID)
    .values(session_id=None, session_host=None, session_started_at=None, session_expires_at=None)
)


def touch_daemon_session(session: Session, robot_id: int, expires: dt.datetime) -> None:
    """The robot's daemon is alive (a heartbeat, a result, a failure): its session, if it has one, lasts until ``expires``."""
    session.execute(_TOUCH_SESSION, {"p_robot_id": robot_id, "p_expires": expires})


def hold_daemon_session(session: Session, robot: RobotIdentity, session_id: str | None, host: str | None, now: dt.datetime, lease_seconds: float) -> None:
    """Start or extend this daemon's session on the robot; Conflict (409) if another daemon holds it.

    A daemon that names no session (one from before sessions) is served only
    while no other daemon holds one, and starts none.
    """
    params = {"p_robot_id": robot.id, "p_now": now}
    if session_id is None:
        held = session.execute(_SESSION_HELD, params).first() is not None
    else:
        expires = now + dt.timedelta(seconds=lease_seconds)
        claimed = session.execute(_CLAIM_SESSION, {**params, "p_session_id": session_id, "p_host": host, "p_expires": expires}).first()
        held = claimed is None
        if claimed is not None and claimed.session_started_at == now:  # a new session, not one that goes on
            events.pending(session, "daemon-session-started", robot_id=robot.id, session=session_id, host=host)
    if held:
        holder = session.get(Robot, robot.id)
        since = holder.session_started_at.isoformat(timespec="seconds") if holder.session_started_at else "an unknown time"
        raise Conflict(
            f"robot {holder.name!r} is already driven by another daemon session (on {holder.session_host or 'an unnamed host'}, since {since}); "
            "two daemons on one robot would run trials over each other. Stop that daemon first; if it died, its session lapses "
            "a lease period after it last spoke to the server, once no trial of it is in flight"
        )


def end_daemon_session(session: Session, robot: RobotIdentity, session_id: str) -> bool:
    """The daemon is shutting down: the robot is free for another session at once.  False if it held none."""
    ended = session.execute(_END_SESSION, {"p_robot_id": robot.id, "p_session_id": session_id}).rowcount > 0
    if ended:
        events.pending(session, "daemon-session-ended", robot_id=robot.id, session=session_id)
    return ended
