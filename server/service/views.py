"""Read-side queries that shape runs, generations and individuals for the API and CLI."""

from __future__ import annotations

import datetime as dt

import json
import math
from collections import defaultdict

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from server import schemas
from evolution.direction import Direction
from evolution.fields import restore
from evolution.fsm import FsmSpace
from evolution.registry import optimizer_class
from evolution.surrogate import kendall_tau
from server.service.errors import Conflict, NotFound
from server.service.results import REPLAY_KEY
from server.service.estimates import ReportedBest, reported_bests
from server.service.run_rows import RunKind, get_run, run_kind
from server.service.remeasurements import remeasurement_counts
from server.store.models import Individual, Lease, Robot, Run, Trial, TrialEvent
from server.store.states import RaceState, FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, TrialState


def run_view(session: Session, run: Run) -> schemas.RunView:
    counts = dict(session.execute(select(Trial.state, func.count()).where(Trial.run_id == run.id).group_by(Trial.state)).all())
    rk = run_kind(run)
    basis, reported, single, estimated = reported_bests(session, run)
    bred = session.scalar(select(func.count()).select_from(Individual).where(Individual.run_id == run.id))
    done_trials = counts.get(TrialState.DONE, 0)
    remeasured = remeasurement_counts(session, run.id)
    return schemas.RunView(
        id=run.id,
        name=run.name,
        robot_kind=run.robot_kind,
        kind_options=rk.options,
        optimizer=run.optimizer,
        direction=run.direction.value,
        state=run.state.value,
        generation=run.generation,
        generations=(limit := generation_limit(run)),
        generation_label=generation_label(run.generation, limit),
        seed=run.seed,
        trial_seconds=run.trial_seconds,
        target_fitness=run.target_fitness,
        end_reason=run.end_reason,
        best=best_view(rk, reported, genome_measurements(session, run, reported)),
        best_basis=basis,
        best_single_trial=best_view(rk, single),
        best_estimate=best_view(rk, estimated),
        max_real_trials=run.config.get("max_real_trials"),
        remeasurements=remeasured,
        race=race_view(rk, run),
        trials=schemas.TrialCounts(**{state.value: n for state, n in counts.items()}),
        real_trials=done_trials,
        budget_used=done_trials - remeasured.done,
        robot_seconds=robot_seconds(session, run),
        individuals_bred=bred,
        surrogate=surrogate_status(session, run),
        created_at=run.created_at,
        finished_at=run.finished_at,
        config=run.config,
    )


def genome_measurements(session: Session, run: Run, best: ReportedBest | None) -> list[schemas.Measurement] | None:
    """Every real trial of the best's genome in the run, with who measured it: what its estimate pools."""
    if best is None:
        return None
    rows = _measured_leases(
        Individual.run_id == run.id, Individual.genome == best.estimate.key, Individual.purpose != IndividualPurpose.REFERENCE, session=session
    )
    return [_measurement(lease, fitness, robot, robot_class) for _individual_id, lease, fitness, robot, robot_class in rows]


def _measured_leases(*where, session: Session) -> list:
    """(individual id, lease, fitness, robot name, robot class) of every lease that produced a result, in lease order, where ``where`` holds."""
    return session.execute(
        select(Trial.individual_id, Lease, Trial.fitness, Robot.name, Robot.robot_class)
        .join(Trial, Trial.id == Lease.trial_id)
        .join(Individual, Individual.id == Trial.individual_id)
        .join(Robot, Robot.id == Lease.robot_id)
        .where(Lease.state == LeaseState.COMPLETED, *where)
        .order_by(Lease.id)
    ).all()


def _measurement(lease: Lease, fitness: float, robot: str, robot_class) -> schemas.Measurement:
    return schemas.Measurement(
        lease_id=lease.id,
        trial_id=lease.trial_id,
        fitness=fitness,
        robot=robot,
        robot_class=robot_class.value,
        backend=lease.backend,
        firmware=lease.firmware,
        ended_at=lease.ended_at,
    )


def best_view(rk: RunKind, best: ReportedBest | None, measured_by: list[schemas.Measurement] | None = None) -> schemas.BestIndividual | None:
    if best is None:
        return None
    e = best.estimate
    return schemas.BestIndividual(
        individual_id=best.individual.id,
        generation=best.individual.generation,
        genome=rk.genome_value(e.key),
        fitness=best.best_trial,
        trials=e.trials,
        mean=e.mean,
        stderr=e.stderr if math.isfinite(e.stderr) else None,
        estimate=e.estimate,
        measured_by=measured_by,
    )


def race_view(rk: RunKind, run: Run) -> schemas.RaceStatus | None:
    race = RaceState.of(run.noise_state)
    if race is None:
        return None
    planned = sum(survivors * each for survivors, each in race.schedule[: race.round])
    return schemas.RaceStatus(
        phase=race.phase.value,
        round=race.round,
        rounds=len(race.schedule),
        survivors=[rk.genome_value(k) for k in race.survivors],
        trials=planned if race.racing else sum(s * t for s, t in race.schedule),
        budget=race.budget,
    )


def generation_label(index: int, limit: int | None) -> str:
    """A generation as people count it, from 1: 'generation 5 of 20', or 'generation 5' with no limit.

    The one place the API's 0-based index becomes a person's number; the CLI and
    the page show this label, and number their tables' generations the same way.
    """
    return f"generation {index + 1}" + (f" of {limit}" if limit is not None else "")


def robot_seconds(session: Session, run: Run) -> float:
    """Robot time the run used, measured: grant to end of every ended lease (a failed attempt costs robot time too).

    Summed in the database: GET /runs shows it for every run every 2 s on the page,
    and a long run has tens of thousands of leases.  SQLite keeps naive UTC text
    (julianday, to about 0.1 ms), PostgreSQL timestamps with a zone (an interval's epoch).
    """
    if session.get_bind().dialect.name == "sqlite":
        seconds = (func.julianday(Lease.ended_at) - func.julianday(Lease.granted_at)) * 86400.0
    else:
        seconds = func.extract("epoch", Lease.ended_at - Lease.granted_at)
    total = session.scalar(
        select(func.coalesce(func.sum(seconds), 0.0)).join(Trial, Trial.id == Lease.trial_id).where(Trial.run_id == run.id, Lease.ended_at.is_not(None))
    )
    return round(max(0.0, float(total)), 3)


def generation_limit(run: Run) -> int | None:
    optimizer = optimizer_class(run.optimizer)
    return optimizer.generation_limit_of(restore(optimizer.settings_type, run.config[optimizer.settings_field]))


RANK_PAIRS = 50  # recent prediction/measurement pairs behind the reported accuracy


def surrogate_status(session: Session, run: Run) -> schemas.SurrogateStatus:
    settings = run.config.get("surrogate", {})
    by_source = dict(
        session.execute(
            select(Individual.fitness_source, func.count()).where(Individual.run_id == run.id).group_by(Individual.fitness_source)
        ).all()
    )
    own_trial = select(Trial.id).where(Trial.individual_id == Individual.id, Trial.state == TrialState.DONE).exists()
    reused = session.scalar(
        select(func.count()).select_from(Individual).where(Individual.run_id == run.id, Individual.fitness_source == FitnessSource.REAL, ~own_trial)
    )
    pairs = session.execute(
        select(Individual.predicted_fitness, Individual.fitness)
        .where(Individual.run_id == run.id, Individual.predicted_fitness.is_not(None), Individual.fitness_source == FitnessSource.REAL, own_trial)
        .order_by(Individual.id.desc())
        .limit(RANK_PAIRS)
    ).all()
    tau = kendall_tau([p for p, _ in pairs], [f for _, f in pairs]) if len(pairs) >= 2 else float("nan")
    return schemas.SurrogateStatus(
        enabled=bool(settings.get("enabled", False)),
        adaptive=bool(settings.get("adaptive", False)),
        predicted_individuals=by_source.get(FitnessSource.PREDICTED, 0),
        reused_individuals=reused,
        rank_tau=tau if math.isfinite(tau) else None,
        rank_pairs=len(pairs),
    )


def list_runs(session: Session) -> list[schemas.RunView]:
    return [run_view(session, run) for run in session.scalars(select(Run).order_by(Run.id)).all()]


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


def generation_individuals(
    session: Session, run_id: int, generation: int, limit: int | None = None, after_index: int | None = None
) -> tuple[list[schemas.IndividualView], bool]:
    """A page of a generation's individuals in index order, from after ``after_index``; and whether more follow."""
    run = get_run(session, run_id)
    query = select(Individual).where(Individual.run_id == run_id, Individual.generation == generation)
    if after_index is not None:
        query = query.where(Individual.index_in_generation > after_index)
    query = query.order_by(Individual.index_in_generation)
    individuals = session.scalars(query.limit(limit + 1) if limit is not None else query).all()
    more = limit is not None and len(individuals) > limit
    rk = run_kind(run)
    page = individuals[:limit]
    measured = measurements_of(session, [ind.id for ind in page])
    parents = generations_of_parents(session, page)
    return [individual_view(rk, ind, measured.get(ind.id, []), parents) for ind in page], more


def measurements_of(session: Session, individual_ids: list[int]) -> dict[int, list[schemas.Measurement]]:
    """Per individual, the attempts that produced a result, with who measured them (one query for a page)."""
    if not individual_ids:
        return {}
    found: dict[int, list[schemas.Measurement]] = {}
    for individual_id, lease, fitness, robot, robot_class in _measured_leases(Trial.individual_id.in_(individual_ids), session=session):
        found.setdefault(individual_id, []).append(_measurement(lease, fitness, robot, robot_class))
    return found


def one_individual(session: Session, run_id: int, individual_id: int) -> schemas.IndividualView:
    run = get_run(session, run_id)
    individual = session.get(Individual, individual_id)
    if individual is None or individual.run_id != run_id:
        raise NotFound(f"run {run_id} has no individual {individual_id}")
    return individual_view(
        run_kind(run), individual, measurements_of(session, [individual.id]).get(individual.id, []), generations_of_parents(session, [individual])
    )


def generations_of_parents(session: Session, individuals: list[Individual]) -> dict[int, int]:
    """The generation of every parent of these individuals, one query (a steady-state parent may be of any earlier generation)."""
    ids = sorted({p for ind in individuals for p in (ind.parent_a_id, ind.parent_b_id) if p is not None})
    found: dict[int, int] = {}
    for chunk in _chunks(ids):
        found.update(session.execute(select(Individual.id, Individual.generation).where(Individual.id.in_(chunk))).all())
    return found


def individual_view(
    rk: RunKind, ind: Individual, measured_by: list[schemas.Measurement] | None = None, parent_generation: dict[int, int] | None = None
) -> schemas.IndividualView:
    genome = rk.genome_value(ind.genome)
    parents = [p for p in (ind.parent_a_id, ind.parent_b_id) if p is not None]
    return schemas.IndividualView(
        id=ind.id,
        generation=ind.generation,
        index=ind.index_in_generation,
        number=ind.number,
        genome=genome,
        fsm=fsm_view(rk.space, genome) if isinstance(rk.space, FsmSpace) else None,
        decoded=rk.decode(ind.genome),
        operator=ind.operator,
        parent_ids=parents,
        parent_generations=[(parent_generation or {}).get(p) for p in parents],
        status=ind.status.value,
        fitness=ind.fitness,
        fitness_source=ind.fitness_source.value if ind.fitness_source else None,
        predicted_fitness=ind.predicted_fitness,
        predicted_error=ind.predicted_error,
        real_trials=ind.fitness_trials,
        told=ind.told,
        purpose=ind.purpose.value,
        measured_by=measured_by or [],
    )


def fsm_view(space: FsmSpace, genome: dict) -> schemas.FsmView:
    fsm = space.parse(genome)
    return schemas.FsmView(
        states=[
            schemas.FsmStateView(
                number=number,
                variables={v.name: x for v, x in zip(space.variables, state.variables)},
                transitions=[
                    schemas.FsmTransitionView(priority=p, variable=space.conditions[t.variable].name, op=t.op, constant=t.constant, target=t.target + 1)
                    for p, t in enumerate(state.transitions, start=1)
                ],
            )
            for number, state in enumerate(fsm.states, start=1)
        ],
        transitions=fsm.transition_count,
    )


def fsm_structure(session: Session, run_id: int) -> list[schemas.FsmStructurePoint]:
    """State and transition counts of every candidate the optimizer asked, in order, with the best so far."""
    run = get_run(session, run_id)
    if not isinstance(run_kind(run).space, FsmSpace):
        raise Conflict(f"run {run_id} evolves {run.robot_kind} genomes, not FSMs")
    rows = session.execute(
        select(Individual.id, Individual.number, Individual.genome, Individual.fitness)
        .where(Individual.run_id == run_id, Individual.purpose == IndividualPurpose.SEARCH)
        .order_by(Individual.number)
    ).all()
    points, best = [], None
    for individual_id, number, key, fitness in rows:
        states = json.loads(key)["states"]
        size = (len(states), sum(len(s["transitions"]) for s in states))
        if fitness is not None and (best is None or run.direction.sign * fitness > run.direction.sign * best[0]):
            best = (fitness, size[0])
        points.append(
            schemas.FsmStructurePoint(
                number=number, individual_id=individual_id, states=size[0], transitions=size[1], fitness=fitness,
                best_states=best[1] if best else None, best_fitness=best[0] if best else None,
            )
        )
    return points


def best_replay(session: Session, run_id: int) -> schemas.TrialReplay:
    """The replay of the run's best real trial that kept one (the server keeps a replay only for a new best, see queue.py)."""
    run = get_run(session, run_id)
    order = Trial.fitness.desc() if run.direction is Direction.MAXIMIZE else Trial.fitness.asc()
    for trial in session.scalars(
        select(Trial)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run_id, Trial.state == TrialState.DONE, Individual.purpose != IndividualPurpose.REFERENCE)
        .order_by(order, Trial.id)
        .limit(REPLAY_SEARCH_LIMIT)
    ):
        if isinstance(trial.raw_result, dict) and isinstance(trial.raw_result.get(REPLAY_KEY), dict):
            return schemas.TrialReplay(trial_id=trial.id, individual_id=trial.individual_id, fitness=trial.fitness, replay=trial.raw_result[REPLAY_KEY])
    raise NotFound(f"run {run_id} has no trial with a replay")


REPLAY_SEARCH_LIMIT = 100  # replays are kept for new bests only, so the best trial has one unless it tied


def trials_in_flight(session: Session, run_id: int) -> list[schemas.TrialInFlight]:
    """Active leases of a run, oldest first: what every robot is doing now."""
    get_run(session, run_id)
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
            )
        )
    return in_flight


def _keyset_page(query: Select, key, limit: int, after: int | None, newest_first: bool) -> Select:
    """``query``'s page after the cursor ``after``, ordered by the id column ``key`` (or newest first), with one row more than
    ``limit``: the caller sees whether more follow."""
    if after is not None:
        query = query.where(key < after if newest_first else key > after)
    return query.order_by(key.desc() if newest_first else key).limit(limit + 1)


def _chunks(ids: list[int], size: int = 500):
    """Bounded IN lists, whatever the run's size."""
    for start in range(0, len(ids), size):
        yield ids[start : start + size]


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
    records = [
        schemas.TrialRecord(
            lease_id=lease.id,
            run_id=trial.run_id,
            trial_id=trial.id,
            individual_id=individual.id,
            generation=individual.generation,
            index=individual.index_in_generation,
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


def run_individuals(session: Session, run_id: int) -> list[schemas.IndividualView]:
    """Every individual of the run, by generation and index, genomes decoded: the individuals download."""
    run = get_run(session, run_id)
    rk = run_kind(run)
    individuals = session.scalars(
        select(Individual).where(Individual.run_id == run_id).order_by(Individual.generation, Individual.index_in_generation, Individual.id)
    ).all()
    measured: dict[int, list[schemas.Measurement]] = {}
    for chunk in _chunks([ind.id for ind in individuals]):
        measured.update(measurements_of(session, chunk))
    generation_of = {ind.id: ind.generation for ind in individuals}  # every parent is of the run
    return [individual_view(rk, ind, measured.get(ind.id, []), generation_of) for ind in individuals]
