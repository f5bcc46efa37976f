"""Batches: ask the optimizer for as much work as the robots can take, store the candidates as individuals, and queue their trials by the sampling plan."""

from __future__ import annotations


from sqlalchemy import func, insert, or_, select
from sqlalchemy.orm import Session

from evolution.optimizer import Candidate, Optimizer
from evolution.sampling import plan_generation
from server.service.estimates import noise_settings, real_measurements
from server.store.models import Individual, Robot, Run, RunRobot, Trial
from server.store.states import IndividualStatus, RunState, TrialState

from server.service.remeasurements import add_remeasurements
from server.service.optimizer_store import asked_candidates, forget_asked
from server.service.run_rows import committed_trials, enqueue_first_trials, finish_run, mark_due, record_event, run_kind, sampling_settings, search_budget
from server.service.sampling_plan import apply_plan


# The optimizer's candidates stored per write transaction (with their first trials).  Storing a
# generation of 10,000 in one held SQLite's write lock for 1.5 s, and every robot's lease waited
# behind it; a bigger batch is stored a chunk a transaction by the conductor (store_next_chunk).
# 200 is about 20 ms of write lock here; 500 and 100 gave robots no better leases
# (bench/big_run_lease_latency.py).
STORED_PER_TRANSACTION = 200


def _robot_capacity(session: Session, run: Run) -> int:
    """How many more trials the robots could take now: its kind's robots, less what is already out.

    0 while every robot has work (a steady-state optimizer then breeds
    nothing: it waits for the next result, and breeds from it); at least 1
    when nothing is out, so a run with no robot registered yet still starts.
    """
    robots = robots_that_may_measure(session, run)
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


def robots_that_may_measure(session: Session, run: Run, names: list[str] | None = None) -> int:
    """As the lease query decides; ``names``: a run being created, whose run_robots rows are not written yet."""
    may_measure = [Robot.kind == run.robot_kind, Robot.revoked_at.is_(None)]
    if run.robot_class is not None:
        may_measure.append(Robot.robot_class == run.robot_class)
    if names is not None:
        may_measure.append(Robot.name.in_(names))
    elif run.robots_restricted:
        may_measure.append(Robot.id.in_(select(RunRobot.robot_id).where(RunRobot.run_id == run.id)))
    return session.scalar(select(func.count()).select_from(Robot).where(*may_measure)) or 0


def _within_budget(session: Session, run: Run, wanted: int) -> int:
    # An optimizer that asks as many as robots are free must not overrun the budget either.
    budget = search_budget(run)
    if budget is None:
        return wanted
    committed = committed_trials(session, run) if run.id is not None else 0  # a run being created has none
    return min(wanted, max(0, budget - committed - noise_settings(run).remeasure_per_generation))


def ask_first_batch(session: Session, run: Run, optimizer: Optimizer, names: list[str] | None) -> list[Candidate]:
    """A run's first ask, made before the write transaction that creates it (``run`` is not stored yet; a read session will do).

    Breeding a first generation of 10,000 took 0.1 s, and on SQLite every
    robot's lease would wait for it behind the write lock.
    """
    return optimizer.ask(_within_budget(session, run, max(robots_that_may_measure(session, run, names), 1)))


def ask_and_enqueue(session: Session, run: Run, optimizer: Optimizer) -> bool:
    """Ask for as much work as the robots can take; False if the optimizer had nothing to give."""
    return enqueue_asked(session, run, optimizer.ask(_within_budget(session, run, _robot_capacity(session, run))))


def enqueue_asked(session: Session, run: Run, candidates: list[Candidate]) -> bool:
    """Store the optimizer's candidates as individuals and queue their trials; False if there were none."""
    if not candidates:
        return False
    run.generation = max(run.generation, max(c.generation for c in candidates))
    record_event(session, run, "batch-asked", {"generation": candidates[0].generation, "candidates": len(candidates), "first_number": candidates[0].number})
    if len(candidates) > STORED_PER_TRANSACTION and not sampling_settings(run).enabled:
        run.storing_ask_first, run.storing_ask_count = candidates[0].number, len(candidates)
        _store_chunk(session, run, candidates[:STORED_PER_TRANSACTION])
        mark_due(session, run)  # the conductor stores the rest, a chunk a transaction (store_next_chunk)
        return True
    individuals = _store_candidates(session, run, candidates)
    _enqueue_batch(session, run, individuals)
    add_remeasurements(session, run, batch=individuals[0].batch)
    return True


def store_next_chunk(session: Session, run: Run) -> None:
    """The next chunk of the ask being stored (``runs.storing_ask_first``), with its first trials; the last one ends the storing.

    The conductor's work, one chunk per write transaction: robots lease in
    between.  A conductor that starts after a crash stores from where the
    last committed chunk ended, with the candidates asked again.
    """
    if run.state.is_finished():  # cancelled meanwhile: the rest is never measured, so never stored
        _end_storing(session, run)
        return
    try:
        candidates = asked_candidates(session, run)
    except RuntimeError as exc:  # the journal does not give the same candidates again: the run cannot go on
        _end_storing(session, run)
        finish_run(session, run, RunState.FAILED, f"optimizer {run.optimizer} failed while its batch was stored: {exc}")
        return
    stored = _stored_of_ask(session, run)
    chunk = candidates[stored : stored + STORED_PER_TRANSACTION]
    if chunk:
        _store_chunk(session, run, chunk)
    if stored + len(chunk) < len(candidates):
        mark_due(session, run)
        return
    batch = _batch_of_ask(session, run)  # the first candidate's, as for a batch stored whole
    _end_storing(session, run)
    add_remeasurements(session, run, batch=batch)
    mark_due(session, run)  # anything settled meanwhile is told now, as after any ask


def _store_chunk(session: Session, run: Run, candidates: list[Candidate]) -> None:
    """Store candidates and queue a trial each (for a run without the sampling plan, which decides over the whole batch at once).

    Their columns are read back, not individuals: loading them as ORM objects
    was a quarter of a chunk's time under the write lock.
    """
    _insert_candidates(session, run, candidates)
    columns = (Individual.id, Individual.number, Individual.batch, Individual.generation, Individual.index_in_generation)
    by_number = {row.number: row for row in session.execute(select(*columns).where(*_of_candidates(run, candidates)))}
    enqueue_first_trials(session, run, [by_number[c.number] for c in candidates])


def _batch_of_ask(session: Session, run: Run) -> int:
    return session.scalar(select(Individual.batch).where(Individual.run_id == run.id, Individual.number == run.storing_ask_first))


def _end_storing(session: Session, run: Run) -> None:
    forget_asked(session, run)
    run.storing_ask_first = run.storing_ask_count = None


def unstored_candidates(session: Session, run: Run) -> int:
    """Candidates of the ask being stored that are not stored yet (each will have one trial)."""
    return 0 if run.storing_ask_first is None else run.storing_ask_count - _stored_of_ask(session, run)


def storing_progress(session: Session, run: Run) -> tuple[int, int] | None:
    """(stored, of) while the conductor stores a big batch, else None."""
    return None if run.storing_ask_first is None else (_stored_of_ask(session, run), run.storing_ask_count)


def _stored_of_ask(session: Session, run: Run) -> int:
    # Stored in the ask's order, so the count says where the next chunk starts.
    last = run.storing_ask_first + run.storing_ask_count - 1
    return session.scalar(
        select(func.count()).select_from(Individual).where(Individual.run_id == run.id, Individual.number.between(run.storing_ask_first, last))
    )


def _store_candidates(session: Session, run: Run, candidates: list[Candidate]) -> list[Individual]:
    _insert_candidates(session, run, candidates)
    stored = session.scalars(select(Individual).where(*_of_candidates(run, candidates)))
    by_number = {i.number: i for i in stored}
    return [by_number[c.number] for c in candidates]


def _of_candidates(run: Run, candidates: list[Candidate]) -> list:
    # One ask's candidates are numbered one after the other (evolution/optimizer.py).
    return [Individual.run_id == run.id, Individual.number.between(candidates[0].number, candidates[-1].number)]


def _insert_candidates(session: Session, run: Run, candidates: list[Candidate]) -> None:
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

