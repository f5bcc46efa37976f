"""Individuals as the API shows them: a generation's page, one individual, every one of a run; who measured them; their FSMs, and the best trial's replay."""

from __future__ import annotations

import json

from sqlalchemy import select
from sqlalchemy.orm import Session

from server import schemas
from evolution.direction import Direction
from evolution.fsm import FsmSpace, reachable_states
from robot_kinds.base import FsmLegend
from server.service.errors import Conflict, NotFound
from server.service.results import REPLAY_KEY
from server.service.estimates import ReportedBest
from server.service.run_rows import RunKind, get_run, run_kind
from server.store.models import Individual, Lease, Robot, Run, Trial
from server.store.states import IndividualPurpose, LeaseState, TrialState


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
        fsm=fsm_view(rk.space, genome, rk.kind.fsm_legend(rk.options)) if isinstance(rk.space, FsmSpace) else None,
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


def fsm_view(space: FsmSpace, genome: dict, legend: FsmLegend | None = None) -> schemas.FsmView:
    """The FSM laid out for drawing; ``legend`` (the kind's fsm_legend) names what its numbers are and their units."""
    fsm = space.parse(genome)
    reachable = set(reachable_states(fsm))
    conditions = legend.conditions if legend else {}

    def transition(priority: int, t) -> schemas.FsmTransitionView:
        name = space.conditions[t.variable].name
        meaning, unit = conditions.get(name, ("", ""))
        return schemas.FsmTransitionView(
            priority=priority, variable=name, op=t.op, constant=t.constant, target=t.target + 1, variable_meaning=meaning, unit=unit
        )

    return schemas.FsmView(
        states=[
            schemas.FsmStateView(
                number=number,
                reachable=number - 1 in reachable,
                variables={v.name: x for v, x in zip(space.variables, state.variables)},
                transitions=[transition(p, t) for p, t in enumerate(state.transitions, start=1)],
            )
            for number, state in enumerate(fsm.states, start=1)
        ],
        transitions=fsm.transition_count,
        reachable_states=len(reachable),
        variable_units=dict(legend.variable_units) if legend else {},
        condition_legend=legend.line if legend else "",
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
    """The replay of the run's best real trial that kept one (the server keeps a replay only for a new best, see results.py)."""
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


def _chunks(ids: list[int], size: int = 500):
    """Bounded IN lists, whatever the run's size."""
    for start in range(0, len(ids), size):
        yield ids[start : start + size]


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
