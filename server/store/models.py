"""All ORM models, in one file; the Alembic migrations in migrations/ sit beside them."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Enum, Float, ForeignKey, Index, Integer, String, Text, TypeDecorator, UniqueConstraint, text
from sqlalchemy import false as sa_false
from sqlalchemy import true as sa_true
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from evolution.direction import Direction
from server.store.states import FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, RobotClass, RunState, TrialState


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator):
    """Timestamps are stored and returned as aware UTC (SQLite keeps no zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(dt.timezone.utc)
            if dialect.name == "sqlite":
                value = value.replace(tzinfo=None)
        return value

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=dt.timezone.utc)
        return value


def _enum(cls: type) -> Enum:
    # Store the values ("queued"), not the member names; no native DB enum so
    # adding a state is a plain migration on SQLite and PostgreSQL alike.
    return Enum(cls, values_callable=lambda e: [m.value for m in e], native_enum=False, length=16, validate_strings=True)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON}


class Robot(Base):
    __tablename__ = "robots"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    kind: Mapped[str] = mapped_column(String(64))
    # sha256 of the robot's bearer token; the token itself is shown once.
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    last_seen_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    first_seen_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # A daemon whose backend is of the other class is refused (a simulator's
    # numbers must never pass for a real robot's).
    robot_class: Mapped[RobotClass] = mapped_column(_enum(RobotClass), default=RobotClass.HARDWARE, server_default=RobotClass.HARDWARE.value)
    # A revoked robot's token matches no one from that moment on.
    revoked_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # The one daemon session that may use the token now (server/service/robots.py, hold_daemon_session):
    # a second daemon is refused until this one ends or goes silent past session_expires_at.
    session_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    session_host: Mapped[str | None] = mapped_column(String(255), nullable=True)
    session_started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    session_expires_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # The last time its daemon was refused, and why: written after the refusal's own transaction rolled back.
    last_refused_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    last_refusal: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    # Off the default fleet list; an archived robot is revoked.
    archived_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)


class Run(Base):
    __tablename__ = "runs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    robot_kind: Mapped[str] = mapped_column(String(64))
    optimizer: Mapped[str] = mapped_column(String(32))
    # The whole validated run config, as the operator sent it (with defaults filled in).
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    # A snapshot of the optimizer's state_dict() (plain JSON, never pickle), written
    # by the conductor now and then (see optimizer_snapshot_seq).
    # Deferred: it grows with the run (CMA-ES keeps every tell), and only telling needs it.
    optimizer_state: Mapped[dict[str, Any]] = mapped_column(JSON, deferred=True)
    # A fresh random id with every save of optimizer_state: the key of the live
    # optimizer kept in memory (server/service/optimizer_store.py), read without the state.
    optimizer_state_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    # optimizer_state is a snapshot as of operation optimizer_snapshot_seq; the asks and
    # tells after it, up to optimizer_seq, are rows of optimizer_ops (server/service/optimizer_store.py).
    optimizer_seq: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    optimizer_snapshot_seq: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # Whether larger or smaller fitness is better: "best", curves, sampling order and target follow it.
    direction: Mapped[Direction] = mapped_column(_enum(Direction), default=Direction.MAXIMIZE)
    state: Mapped[RunState] = mapped_column(_enum(RunState), default=RunState.RUNNING)
    generation: Mapped[int] = mapped_column(Integer, default=0)
    seed: Mapped[int] = mapped_column(Integer)
    trial_seconds: Mapped[float] = mapped_column(Float)
    target_fitness: Mapped[float | None] = mapped_column(Float, nullable=True)
    end_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow, onupdate=utcnow)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # Off the default run list; only an ended run can be archived, and nothing of it is deleted.
    archived_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # The noise-aware phases the run service keeps beside the optimizer
    # (the racing finale's rounds and survivors, its winner); None before any.
    noise_state: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # Which robots may measure the run: of this class only (None: any), and
    # only those in run_robots when restricted.  Checked in the lease query.
    robot_class: Mapped[RobotClass | None] = mapped_column(_enum(RobotClass), nullable=True)
    robots_restricted: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa_false())
    # Since when the conductor has work here (server/service/conductor.py): a robot's
    # request sets it, the conductor's transaction clears it with the work done.
    due_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # An ask of more candidates than one transaction stores (server/service/batches.py): its
    # first candidate number and its size, until its last chunk is stored; None otherwise.
    storing_ask_first: Mapped[int | None] = mapped_column(Integer, nullable=True)
    storing_ask_count: Mapped[int | None] = mapped_column(Integer, nullable=True)

    individuals: Mapped[list["Individual"]] = relationship(back_populates="run", order_by="Individual.id")


class RunRobot(Base):
    """A robot a restricted run allows (runs.robots_restricted)."""

    __tablename__ = "run_robots"

    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"), primary_key=True)


class Individual(Base):
    """One candidate the optimizer asked for."""

    __tablename__ = "individuals"
    __table_args__ = (
        UniqueConstraint("run_id", "generation", "index_in_generation"),
        Index("uq_individuals_run_number", "run_id", "number", unique=True),
        Index("ix_individuals_run_batch", "run_id", "batch"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), index=True)
    # The optimizer's candidate number, and the ask it came from (the number of
    # the ask's first candidate): a batch is told when all of it is settled.
    number: Mapped[int] = mapped_column(Integer)
    batch: Mapped[int] = mapped_column(Integer)
    generation: Mapped[int] = mapped_column(Integer)
    index_in_generation: Mapped[int] = mapped_column(Integer)
    # The genome space's canonical text (GenomeSpace.key): bits as they are, vectors as JSON.
    genome: Mapped[str] = mapped_column(Text)
    parent_a_id: Mapped[int | None] = mapped_column(ForeignKey("individuals.id"), nullable=True)
    parent_b_id: Mapped[int | None] = mapped_column(ForeignKey("individuals.id"), nullable=True)
    # Unbounded on PostgreSQL: a steady-state offspring names every mutation it had (up to 101
    # characters).  SQLite ignores a VARCHAR's length, so its column keeps its declared 64 (migration 0006).
    operator: Mapped[str] = mapped_column(String(64).with_variant(Text(), "postgresql"))
    status: Mapped[IndividualStatus] = mapped_column(_enum(IndividualStatus), default=IndividualStatus.PENDING)
    fitness: Mapped[float | None] = mapped_column(Float, nullable=True)
    fitness_source: Mapped[FitnessSource | None] = mapped_column(_enum(FitnessSource), nullable=True)
    # Real measurements averaged into ``fitness`` (more than one when a
    # genome measured before is reused); 0 while predicted or pending.
    fitness_trials: Mapped[int] = mapped_column(Integer, default=0)
    # What the surrogate predicted when it was consulted, kept after a real
    # measurement replaces it so the model's accuracy can be judged.
    predicted_fitness: Mapped[float | None] = mapped_column(Float, nullable=True)
    predicted_error: Mapped[float | None] = mapped_column(Float, nullable=True)
    # Its fitness (or "given up") has been told to the optimizer; a result
    # arriving after that is stored and shown, never told again.
    told: Mapped[bool] = mapped_column(Boolean, default=False)
    # Only SEARCH individuals are the optimizer's; the others are trials the
    # run service added (re-measurements, the racing finale, calibration).
    # Theirs have negative numbers, so the optimizer's numbering stays its own.
    purpose: Mapped[IndividualPurpose] = mapped_column(_enum(IndividualPurpose), default=IndividualPurpose.SEARCH)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)

    run: Mapped[Run] = relationship(back_populates="individuals")


class Trial(Base):
    __tablename__ = "trials"
    __table_args__ = (
        Index("ix_trials_state_kind", "state", "robot_kind"),
        Index("ix_trials_awaiting_conductor", "run_id", sqlite_where=text("awaiting_conductor"), postgresql_where=text("awaiting_conductor")),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), index=True)
    individual_id: Mapped[int] = mapped_column(ForeignKey("individuals.id"), index=True)
    # Denormalised so the lease query needs no join.
    robot_kind: Mapped[str] = mapped_column(String(64))
    state: Mapped[TrialState] = mapped_column(_enum(TrialState), default=TrialState.QUEUED)
    # Leases granted so far; the trial fails when it reaches max_attempts
    # leases that expired or failed.
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer)
    robot_id: Mapped[int | None] = mapped_column(ForeignKey("robots.id"), nullable=True)
    lease_deadline: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # Seed for the start pose of a simulated trial; a real robot ignores it.
    trial_seed: Mapped[int] = mapped_column(Integer)
    trial_seconds: Mapped[float] = mapped_column(Float)
    # A fresh copy queued after this trial failed points back to it.
    replaces_trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"), nullable=True)
    # Only this robot may lease it: a drift calibration trial measures one particular robot.
    # (No foreign-key constraint: SQLite cannot add one to an existing table without rebuilding it.)
    pinned_robot_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    fitness: Mapped[float | None] = mapped_column(Float, nullable=True)
    raw_result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    failure_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    leased_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # A result the conductor has not applied its per-trial rules to yet (twins, calibration).
    awaiting_conductor: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa_false())


class Lease(Base):
    """One robot's claim on one trial attempt."""

    __tablename__ = "leases"
    # The leases in flight by deadline, for the reaper and the probe every lease request makes
    # (queue.lease_next_trial): the finished ones, all but a few of the table, are not in it.
    __table_args__ = (
        Index("ix_leases_active_deadline", "deadline", sqlite_where=text("state = 'active'"), postgresql_where=text("state = 'active'")),
        # A robot holds one trial at a time (issue 29): a second grant while one is in flight is refused by the database itself.
        Index("uq_leases_one_active_per_robot", "robot_id", unique=True, sqlite_where=text("state = 'active'"), postgresql_where=text("state = 'active'")),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), index=True)
    robot_id: Mapped[int] = mapped_column(ForeignKey("robots.id"), index=True)
    attempt: Mapped[int] = mapped_column(Integer)
    state: Mapped[LeaseState] = mapped_column(_enum(LeaseState), default=LeaseState.ACTIVE)
    granted_at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    deadline: Mapped[dt.datetime] = mapped_column(UTCDateTime())
    last_heartbeat_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    progress: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    # Provenance (issue 14): what measured, as the daemon declared it with
    # its lease request, and the robot's battery as its result reported it.
    backend: Mapped[str | None] = mapped_column(String(64), nullable=True)
    backend_version: Mapped[str | None] = mapped_column(String(64), nullable=True)
    firmware: Mapped[str | None] = mapped_column(String(128), nullable=True)
    daemon_host: Mapped[str | None] = mapped_column(String(255), nullable=True)
    battery_start_v: Mapped[float | None] = mapped_column(Float, nullable=True)
    battery_end_v: Mapped[float | None] = mapped_column(Float, nullable=True)
    # Start-pose policy "operator": when someone confirmed the robot is placed for this attempt.
    placed_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    ended_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime(), nullable=True)
    # sha256 of the canonical result body, so a repeated post is recognised.
    result_digest: Mapped[str | None] = mapped_column(String(64), nullable=True)
    failure_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    # The server that granted the lease or took its last heartbeat (Settings.server_name):
    # a server's restart could only have interrupted the robots it was serving.
    served_by: Mapped[str | None] = mapped_column(String(64), nullable=True)
    # Restart graces since the robot last spoke to this lease (its grant, a heartbeat): bounded, so that
    # a crash-looping server cannot keep a lease nobody measures alive (server/service/expiry.py).
    restart_graces: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # False when the robot reported the trial failed before it started it: the attempt was given back.
    attempt_counted: Mapped[bool] = mapped_column(Boolean, default=True, server_default=sa_true())


class OptimizerOp(Base):
    """One ask or tell of a run's optimizer, in order: replayed on top of the last snapshot to rebuild it."""

    __tablename__ = "optimizer_ops"
    __table_args__ = (UniqueConstraint("run_id", "seq", name="uq_optimizer_ops_run_seq"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    seq: Mapped[int] = mapped_column(Integer)
    # {"tell": [[number, fitness or null], ...]} or {"ask": n, "first": number or null, "count": k}
    op: Mapped[dict[str, Any]] = mapped_column(JSON)


class TrialEvent(Base):
    """Append-only history: every lease, expiry, requeue, result and failure."""

    __tablename__ = "trial_events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), index=True)
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"), nullable=True, index=True)
    lease_id: Mapped[int | None] = mapped_column(ForeignKey("leases.id"), nullable=True)
    at: Mapped[dt.datetime] = mapped_column(UTCDateTime(), default=utcnow)
    event: Mapped[str] = mapped_column(String(32))
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
