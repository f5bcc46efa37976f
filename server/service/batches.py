"""Batches: ask the optimizer for as much work as the robots can take, store the candidates as individuals, and queue their trials by the sampling plan."""

from __future__ import annotations


from sqlalchemy import func, insert, or_, select
from sqlalchemy.orm import Session

from evolution.optimizer import Candidate, Optimizer
from evolution.sampling import plan_generation
from server.service.estimates import noise_settings, real_measurements
from server.store.models import Individual, Robot, Run, RunRobot, Trial
from server.store.states import IndividualStatus, TrialState

from server.service.remeasurements import add_remeasurements
from server.service.run_rows import committed_trials, enqueue_first_trials, record_event, run_kind, sampling_settings, search_budget
from server.service.sampling_plan import apply_plan


def _robot_capacity(session: Session, run: Run) -> int:
    """How many more trials the robots could take now: its kind's robots, less what is already out.

    0 while every robot has work (a steady-state optimizer then breeds
    nothing: it waits for the next result, and breeds from it); at least 1
    when nothing is out, so a run with no robot registered yet still starts.
    """
    may_measure = [Robot.kind == run.robot_kind, Robot.revoked_at.is_(None)]  # as the lease query decides
    if run.robot_class is not None:
        may_measure.append(Robot.robot_class == run.robot_class)
    if run.robots_restricted:
        may_measure.append(Robot.id.in_(select(RunRobot.robot_id).where(RunRobot.run_id == run.id)))
    robots = session.scalar(select(func.count()).select_from(Robot).where(*may_measure)) or 0
    revoked = select(Robot.id).where(Robot.revoked_at.is_not(None))
    out = session.scalar(
        select(func.count())
        .select_from(Trial)
        .where(
            Trial.run_id == run.id,
            Trial.state.in_([TrialState.QUEUED, TrialState.LEASED]),
            # A revoked robot's calibration trial (its lease expired after the revoke) waits for no one.
            or_(Trial.pinned_robot_id.is_(None), Trial.pinned_robot_id.not_in(revoked)),
        )
    )
    return max(robots - out, 0 if out else 1)


def ask_and_enqueue(session: Session, run: Run, optimizer: Optimizer) -> bool:
    """Ask for as much work as the robots can take; False if the optimizer had nothing to give."""
    wanted = _robot_capacity(session, run)
    budget = search_budget(run)
    if budget is not None:  # an optimizer that asks as many as robots are free must not overrun the budget either
        wanted = min(wanted, max(0, budget - committed_trials(session, run) - noise_settings(run).remeasure_per_generation))
    candidates = optimizer.ask(wanted)
    if not candidates:
        return False
    individuals = _store_candidates(session, run, candidates)
    run.generation = max(run.generation, max(c.generation for c in candidates))
    _enqueue_batch(session, run, individuals)
    add_remeasurements(session, run, batch=individuals[0].batch)
    record_event(session, run, "batch-asked", {"generation": candidates[0].generation, "candidates": len(candidates), "first_number": candidates[0].number})
    return True


def _store_candidates(session: Session, run: Run, candidates: list[Candidate]) -> list[Individual]:
    space = run_kind(run).space
    wanted = {p for c in candidates for p in c.parents}
    parent_ids = dict(
        session.execute(select(Individual.number, Individual.id).where(Individual.run_id == run.id, Individual.number.in_(wanted))).all()
    ) if wanted else {}
    ask_batch = candidates[0].number
    rows = []
    for c in candidates:
        parents = [parent_ids[p] for p in c.parents]
        rows.append(
            dict(
                run_id=run.id,
                number=c.number,
                batch=ask_batch if c.batch is None else c.batch,
                generation=c.generation,
                index_in_generation=c.index,
                genome=space.key(space.validate(c.genome)),
                parent_a_id=parents[0] if parents else None,
                parent_b_id=parents[1] if len(parents) > 1 else None,
                operator=c.operator,
                status=IndividualStatus.PENDING,
            )
        )
    # One bulk insert, then one query for them back: the unit of work took 2 s
    # of the write lock for a 10,000-individual generation (and an ordered
    # INSERT ... RETURNING runs row by row on SQLite).
    session.connection().execute(insert(Individual.__table__), rows)  # Core: the ORM's bulk path costs twice as much a row
    numbers = [c.number for c in candidates]
    stored = session.scalars(
        select(Individual).where(Individual.run_id == run.id, Individual.number.between(min(numbers), max(numbers)))
    ).all()
    by_number = {i.number: i for i in stored}
    return [by_number[n] for n in numbers]


def _enqueue_batch(session: Session, run: Run, individuals: list[Individual]) -> None:
    settings = sampling_settings(run)
    if not settings.enabled:
        # The seed's plain GA: every individual gets its own real trial.
        enqueue_first_trials(session, run, individuals)
        return
    rk = run_kind(run)
    plan = plan_generation(
        individuals[0].generation,
        [i.genome for i in individuals],
        real_measurements(session, run),
        settings,
        rk.kind.surrogate_distance(rk.options),
        rk.space,
        run.direction,
    )
    apply_plan(session, run, individuals, plan)

