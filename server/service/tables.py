"""A run's tables: its generations, its trials in flight, its trial records and events in keyset pages; and a robot's row."""

from __future__ import annotations

import datetime as dt

import math
from collections import defaultdict

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from server import schemas
from server.service.run_rows import RunKind, get_run, run_kind, run_kind_of
from server.store.models import Individual, Lease, Robot, Run, Trial, TrialEvent
from server.store.states import FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, TrialState


def generation_stats(session: Session, run_id: int) -> list[schemas.GenerationStats]:
    run = get_run(session, run_id)
    # The optimizer's own individuals: re-measurements and race trials of older genomes would blur a generation's curve.
    search = Individual.purpose == IndividualPurpose.SEARCH
    individuals = session.scalars(select(Individual).where(Individual.run_id == run_id, search)).all()
    done_by_gen = dict(
        session.execute(
            select(Individual.generation, func.count())
            .join(Trial, Trial.individual_id == Individual.id)
            .where(Individual.run_id == run_id, search, Trial.state == TrialState.DONE)
            .group_by(Individual.generation)
        ).all()
    )
    leases_by_gen = dict(
        session.execute(
            select(Individual.generation, func.count())
            .join(Trial, Trial.individual_id == Individual.id)
            .join(Lease, Lease.trial_id == Trial.id)
            .where(Individual.run_id == run_id, search)
            .group_by(Individual.generation)
        ).all()
    )
    by_gen: dict[int, list[Individual]] = defaultdict(list)
    for ind in individuals:
        by_gen[ind.generation].append(ind)
    stats = []
    for gen in sorted(by_gen):
        real = [i.fitness for i in by_gen[gen] if i.fitness_source == FitnessSource.REAL]
        predicted = sum(1 for i in by_gen[gen] if i.fitness_source == FitnessSource.PREDICTED)
        stats.append(
            schemas.GenerationStats(
                generation=gen,
                individuals=len(by_gen[gen]),
                evaluated=len(real),
                predicted=predicted,
                pending=sum(1 for i in by_gen[gen] if i.status == IndividualStatus.PENDING),
                max=max(real) if real else None,
                mean=sum(real) / len(real) if real else None,
                min=min(real) if real else None,
                best=run.direction.best(real),
                real_trials=done_by_gen.get(gen, 0),
                attempts=leases_by_gen.get(gen, 0),
            )
        )
    return stats


def trials_in_flight(session: Session, run_id: int) -> list[schemas.TrialInFlight]:
    """Active leases of a run, oldest first: what every robot is doing now."""
    run = get_run(session, run_id)
    rk = run_kind(run)
    rows = session.execute(
        select(Lease, Trial, Robot.name, Individual.generation)
        .join(Trial, Trial.id == Lease.trial_id)
        .join(Robot, Robot.id == Lease.robot_id)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run_id, Lease.state == LeaseState.ACTIVE)
        .order_by(Lease.granted_at, Lease.id)
    ).all()
    in_flight = []
    for lease, trial, robot_name, generation in rows:
        elapsed = (lease.progress or {}).get("elapsed_s")
        in_flight.append(
            schemas.TrialInFlight(
                lease_id=lease.id,
                trial_id=trial.id,
                individual_id=trial.individual_id,
                generation=generation,
                robot_id=lease.robot_id,
                robot=robot_name,
                attempt=lease.attempt,
                trial_seconds=trial.trial_seconds,
                granted_at=lease.granted_at,
                last_heartbeat_at=lease.last_heartbeat_at,
                lease_deadline=lease.deadline,
                # progress is the robot's free-form dict: only a finite number counts as elapsed time
                elapsed_s=float(elapsed) if isinstance(elapsed, (int, float)) and not isinstance(elapsed, bool) and math.isfinite(elapsed) else None,
                progress=lease.progress,
                start_mark=None if (mark := rk.start_mark(trial.trial_seed)) is None else mark.number,
            )
        )
    return in_flight


def _keyset_page(query: Select, key, limit: int, after: int | None, newest_first: bool) -> Select:
    """``query``'s page after the cursor ``after``, ordered by the id column ``key`` (or newest first), with one row more than
    ``limit``: the caller sees whether more follow."""
    if after is not None:
        query = query.where(key < after if newest_first else key > after)
    return query.order_by(key.desc() if newest_first else key).limit(limit + 1)


def _run_kinds(session: Session, run_ids: set[int]) -> dict[int, RunKind]:
    """Each run's kind with its options, read once for a page of trials (a robot's page spans runs)."""
    if not run_ids:
        return {}
    rows = session.execute(select(Run.id, Run.robot_kind, Run.config).where(Run.id.in_(run_ids))).all()
    return {run_id: run_kind_of(robot_kind, config) for run_id, robot_kind, config in rows}


def trial_records(
    session: Session,
    run_id: int | None,
    limit: int,
    after_lease_id: int | None = None,
    with_raw: bool = False,
    robot_name: str | None = None,
    newest_first: bool = False,
) -> tuple[list[schemas.TrialRecord], bool]:
    """A page of leases in the order granted (or newest first), with their provenance (and the result's raw data); and whether more follow.

    Of one run, of one robot, or of one robot in one run; ``after_lease_id`` is
    the page's cursor, in the page's order.
    """
    if run_id is not None:
        get_run(session, run_id)
    query = (
        select(Lease, Trial, Individual, Robot)
        .join(Trial, Trial.id == Lease.trial_id)
        .join(Individual, Individual.id == Trial.individual_id)
        .join(Robot, Robot.id == Lease.robot_id)
    )
    if run_id is not None:
        query = query.where(Trial.run_id == run_id)
    if robot_name is not None:
        query = query.where(Robot.name == robot_name)
    rows = session.execute(_keyset_page(query, Lease.id, limit, after_lease_id, newest_first)).all()
    kinds = _run_kinds(session, {trial.run_id for _lease, trial, _individual, _robot in rows})
    records = [
        schemas.TrialRecord(
            lease_id=lease.id,
            run_id=trial.run_id,
            trial_id=trial.id,
            individual_id=individual.id,
            generation=individual.generation,
            # The run service's own trials (re-measurements, the finale, calibration) have no place in the generation.
            index=individual.index_in_generation if individual.purpose == IndividualPurpose.SEARCH else None,
            genome=kinds[trial.run_id].genome_value(individual.genome),
            purpose=individual.purpose.value,
            attempt=lease.attempt,
            outcome=lease.state.value,
            fitness=trial.fitness if lease.state == LeaseState.COMPLETED else None,
            robot=robot.name,
            robot_class=robot.robot_class.value,
            backend=lease.backend,
            backend_version=lease.backend_version,
            firmware=lease.firmware,
            daemon_host=lease.daemon_host,
            battery_start_v=lease.battery_start_v,
            battery_end_v=lease.battery_end_v,
            granted_at=lease.granted_at,
            ended_at=lease.ended_at,
            served_by=lease.served_by,
            placed_at=lease.placed_at,
            raw=trial.raw_result if with_raw and lease.state == LeaseState.COMPLETED else None,
        )
        for lease, trial, individual, robot in rows[:limit]
    ]
    return records, len(rows) > limit


def robot_view(robot: Robot, lease_outcomes: dict[LeaseState, int], now: dt.datetime) -> schemas.RobotView:
    # A session shows while it lasts: its daemon spoke to the server within a lease period (a lapsed one drives nothing).
    live = robot.session_id is not None and robot.revoked_at is None and robot.session_expires_at is not None and robot.session_expires_at >= now
    return schemas.RobotView(
        id=robot.id,
        name=robot.name,
        kind=robot.kind,
        robot_class=robot.robot_class.value,
        created_at=robot.created_at,
        last_seen_at=robot.last_seen_at,
        first_seen_at=robot.first_seen_at,
        revoked_at=robot.revoked_at,
        archived_at=robot.archived_at,
        last_refused_at=robot.last_refused_at,
        last_refusal=robot.last_refusal,
        trials_done=lease_outcomes.get(LeaseState.COMPLETED, 0),
        trials_failed=lease_outcomes.get(LeaseState.FAILED, 0),
        leases_expired=lease_outcomes.get(LeaseState.EXPIRED, 0),
        session_host=robot.session_host if live else None,
        session_started_at=robot.session_started_at if live else None,
        session_expires_at=robot.session_expires_at if live else None,
    )


def run_events(
    session: Session, run_id: int, limit: int, after_id: int | None = None, newest_first: bool = False
) -> tuple[list[schemas.RunEventRecord], bool]:
    """A page of the run's event log, oldest (or newest) first; and whether more follow."""
    get_run(session, run_id)
    rows = session.scalars(_keyset_page(select(TrialEvent).where(TrialEvent.run_id == run_id), TrialEvent.id, limit, after_id, newest_first)).all()
    page = [
        schemas.RunEventRecord(id=e.id, at=e.at, event=e.event, trial_id=e.trial_id, lease_id=e.lease_id, detail=e.detail) for e in rows[:limit]
    ]
    return page, len(rows) > limit
