"""Run lifecycle: create a run, breed generations, end it.  Connects the GA to the store.

Every function takes an open write session; the caller owns the transaction,
so "the last result of generation g arrives" and "generation g+1 is bred and
queued" commit together or not at all.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from evohil.kinds import get_kind
from server.evolution import BitStringGA, GAConfig, Offspring
from server.evolution.sampling import GenerationPlan, SamplingSettings, acquisition_order, next_adaptive_batch, plan_generation
from server.evolution.surrogate import HammingDistance
from server.schemas import RunConfig
from server.service.errors import Conflict, NotFound
from server.store.models import Individual, Run, Trial, TrialEvent, utcnow
from server.store.states import FitnessSource, IndividualStatus, RunState, TrialState


def trial_seed(run_seed: int, generation: int, index: int, copy: int = 0) -> int:
    """Start-pose seed of one trial, reproducible from the run seed alone."""
    state = np.random.SeedSequence([run_seed, generation, index, copy]).generate_state(1)
    return int(state[0] & 0x7FFFFFFF)


def optimizer_for(run: Run) -> BitStringGA:
    return BitStringGA.from_state_dict(run.optimizer_state)


def create_run(session: Session, config: RunConfig, default_max_attempts: int) -> Run:
    kind = get_kind(config.robot_kind)
    ga = BitStringGA(GAConfig(**config.ga.model_dump()), kind.genome_bits, config.seed)
    filled = config.model_copy(
        update={
            "trial_seconds": config.trial_seconds or kind.trial_seconds_default,
            "max_trial_attempts": config.max_trial_attempts or default_max_attempts,
        }
    )
    run = Run(
        name=filled.name,
        robot_kind=kind.name,
        optimizer=filled.optimizer,
        config=filled.model_dump(mode="json"),
        optimizer_state=ga.state_dict(),
        state=RunState.RUNNING,
        generation=0,
        seed=filled.seed,
        trial_seconds=filled.trial_seconds,
        target_fitness=filled.target_fitness,
    )
    session.add(run)
    session.flush()
    _enqueue_generation(session, run, 0, ga.initial_population(), parent_ids=[])
    record_event(session, run, "run-created", {"population_size": ga.config.population_size})
    return run


def get_run(session: Session, run_id: int, *, for_update: bool = False) -> Run:
    run = session.get(Run, run_id, with_for_update=for_update)
    if run is None:
        raise NotFound(f"run {run_id} does not exist")
    return run


def _enqueue_generation(session: Session, run: Run, generation: int, offspring: list[Offspring], parent_ids: list[int]) -> None:
    def parent(index: int | None) -> int | None:
        return None if index is None else parent_ids[index]

    individuals = [
        Individual(
            run_id=run.id,
            generation=generation,
            index_in_generation=index,
            genome=child.genome,
            parent_a_id=parent(child.parent_a),
            parent_b_id=parent(child.parent_b),
            operator=child.operator,
            status=IndividualStatus.PENDING,
        )
        for index, child in enumerate(offspring)
    ]
    session.add_all(individuals)
    session.flush()
    settings = sampling_settings(run)
    if not settings.enabled:
        # The seed's plain GA: every individual gets its own real trial.
        for individual in individuals:
            enqueue_trial(session, run, individual, copy=0)
        return
    plan = plan_generation(generation, [i.genome for i in individuals], real_measurements(session, run.id), settings, distance_for(run))
    _apply_plan(session, run, individuals, plan)


def sampling_settings(run: Run) -> SamplingSettings:
    return SamplingSettings(**run.config.get("surrogate", {}))


def distance_for(run: Run) -> HammingDistance:
    return HammingDistance(get_kind(run.robot_kind).genome_bits)


def real_measurements(session: Session, run_id: int) -> dict[str, list[float]]:
    """Genome -> every fitness a robot measured for it in this run (the surrogate's only training data)."""
    rows = session.execute(
        select(Individual.genome, Trial.fitness)
        .join(Trial, Trial.individual_id == Individual.id)
        .where(Trial.run_id == run_id, Trial.state == TrialState.DONE)
        .order_by(Trial.id)
    ).all()
    measured: dict[str, list[float]] = {}
    for genome, fitness in rows:
        measured.setdefault(genome, []).append(fitness)
    return measured


def _apply_plan(session: Session, run: Run, individuals: list[Individual], plan: GenerationPlan) -> None:
    for index, (mean, _error) in plan.predicted.items():
        individuals[index].predicted_fitness = mean
    for index in plan.real:
        enqueue_trial(session, run, individuals[index], copy=0)
    for index, (mean, count) in plan.reused.items():
        _set_fitness(individuals[index], mean, FitnessSource.REAL, count)
    for index in plan.predicted_only:
        individual = individuals[index]
        mean, error = plan.predicted[index]
        _set_fitness(individual, mean, FitnessSource.PREDICTED, 0)
        individual.predicted_error = error
    record_event(
        session,
        run,
        "sampling-plan",
        {
            "generation": individuals[0].generation,
            "fully_real": plan.fully_real,
            "real": len(plan.real),
            "predicted": len(plan.predicted_only),
            "reused": len(plan.reused),
            "twins": len(plan.twins),
        },
    )


def _set_fitness(individual: Individual, fitness: float, source: FitnessSource, trials: int) -> None:
    individual.fitness = fitness
    individual.fitness_source = source
    individual.fitness_trials = trials
    individual.status = IndividualStatus.EVALUATED


def settle_twins(session: Session, individual: Individual) -> None:
    """Copies of a genome in the same generation wait for its one measurement, then share it."""
    twins = session.scalars(
        select(Individual).where(
            Individual.run_id == individual.run_id,
            Individual.generation == individual.generation,
            Individual.genome == individual.genome,
            Individual.status == IndividualStatus.PENDING,
            Individual.id != individual.id,
            ~select(Trial.id).where(Trial.individual_id == Individual.id).exists(),
        )
    ).all()
    for twin in twins:
        if individual.status == IndividualStatus.GIVEN_UP:
            twin.status = IndividualStatus.GIVEN_UP
        else:
            _set_fitness(twin, individual.fitness, individual.fitness_source, individual.fitness_trials)


def _request_more_real_trials(session: Session, run: Run, individuals: list[Individual]) -> bool:
    """Adaptive k: while the model ranks this generation poorly, measure the next ones in model order."""
    settings = sampling_settings(run)
    if not (settings.enabled and settings.adaptive):
        return False
    measured_ids = set(
        session.scalars(
            select(Trial.individual_id).where(
                Trial.run_id == run.id, Trial.state == TrialState.DONE, Trial.individual_id.in_([i.id for i in individuals])
            )
        )
    )
    pairs = [(i.predicted_fitness, i.fitness) for i in individuals if i.id in measured_ids and i.predicted_fitness is not None]
    predicted_only = [i for i in individuals if i.fitness_source == FitnessSource.PREDICTED]
    predicted = {i.index_in_generation: (i.predicted_fitness, i.predicted_error) for i in predicted_only}
    by_index = {i.index_in_generation: i for i in individuals}
    remaining, genomes_seen = [], set()
    for index in acquisition_order(predicted, list(predicted)):
        if by_index[index].genome not in genomes_seen:  # one trial per genome; copies become twins
            genomes_seen.add(by_index[index].genome)
            remaining.append(index)
    batch = next_adaptive_batch(pairs, remaining, settings)
    if not batch:
        return False
    for index in batch:
        measured = by_index[index]
        enqueue_trial(session, run, measured, copy=0)
        for individual in predicted_only:
            if individual.genome == measured.genome:  # the measured one, and its twins waiting for it
                individual.fitness, individual.fitness_source, individual.status = None, None, IndividualStatus.PENDING
    record_event(session, run, "adaptive-more-real", {"generation": run.generation, "added": len(batch), "pairs": len(pairs)})
    return True


def enqueue_trial(session: Session, run: Run, individual: Individual, copy: int, replaces: Trial | None = None) -> Trial:
    trial = Trial(
        run_id=run.id,
        individual_id=individual.id,
        robot_kind=run.robot_kind,
        state=TrialState.QUEUED,
        attempt=0,
        max_attempts=run.config["max_trial_attempts"],
        trial_seed=trial_seed(run.seed, individual.generation, individual.index_in_generation, copy),
        trial_seconds=run.trial_seconds,
        replaces_trial_id=replaces.id if replaces else None,
    )
    session.add(trial)
    session.flush()
    return trial


def record_event(session: Session, run: Run, event: str, detail: dict | None = None, trial: Trial | None = None, lease_id: int | None = None) -> None:
    session.add(TrialEvent(run_id=run.id, trial_id=trial.id if trial else None, lease_id=lease_id, event=event, detail=detail))


def handle_failed_trial(session: Session, run: Run, trial: Trial) -> None:
    """A trial used up its attempts: apply the run's policy, and record what was decided."""
    individual = session.get(Individual, trial.individual_id)
    copies = session.scalar(select(func.count()).select_from(Trial).where(Trial.individual_id == individual.id))
    policy = run.config["on_trial_failed"]
    if policy == "requeue" and copies - 1 < run.config["max_requeues"] and not run.state.is_finished():
        fresh = enqueue_trial(session, run, individual, copy=copies, replaces=trial)
        record_event(session, run, "requeued-fresh-copy", {"new_trial_id": fresh.id, "copy": copies}, trial=trial)
        return
    individual.status = IndividualStatus.GIVEN_UP
    settle_twins(session, individual)
    record_event(session, run, "individual-given-up", {"individual_id": individual.id, "policy": policy, "copies": copies}, trial=trial)
    advance_if_generation_complete(session, run)


def advance_if_generation_complete(session: Session, run: Run) -> None:
    """When every individual of the current generation is settled, end the run or breed the next one.

    A generation can be settled the moment it is bred: with ``on_duplicate:
    reuse`` every genome may have been measured before, so it queues no trial
    and no result will ever arrive to advance it.  So keep advancing until a
    generation waits for a trial or the run ends (the bench found a run
    stalled at generation 16 this way).
    """
    while _advance_once(session, run):
        pass


def _advance_once(session: Session, run: Run) -> bool:
    """One step of advance_if_generation_complete; True if it bred a generation to look at again."""
    if run.state.is_finished():
        return False
    # Called on every result: answer "not yet" with one indexed count, not by loading the generation.
    pending = session.scalar(
        select(func.count())
        .select_from(Individual)
        .where(Individual.run_id == run.id, Individual.generation == run.generation, Individual.status == IndividualStatus.PENDING)
    )
    if pending:
        return False
    individuals = session.scalars(
        select(Individual).where(Individual.run_id == run.id, Individual.generation == run.generation).order_by(Individual.index_in_generation)
    ).all()
    if _request_more_real_trials(session, run, individuals):
        return False
    evaluated = [ind for ind in individuals if ind.status == IndividualStatus.EVALUATED and ind.fitness is not None]
    ga = optimizer_for(run)
    best_real = best_real_fitness(session, run.id)
    if not evaluated:
        _finish(session, run, RunState.FAILED, f"generation {run.generation} has no evaluated individual: every trial failed")
    elif run.target_fitness is not None and best_real is not None and best_real >= run.target_fitness:
        _finish(session, run, RunState.COMPLETED, f"target fitness {run.target_fitness:g} reached ({best_real:g})")
    elif run.generation + 1 >= ga.config.generations:
        _finish(session, run, RunState.COMPLETED, f"generation limit {ga.config.generations} reached")
    else:
        offspring = ga.next_generation(run.generation, [i.genome for i in evaluated], [i.fitness for i in evaluated])
        run.generation += 1
        _enqueue_generation(session, run, run.generation, offspring, parent_ids=[i.id for i in evaluated])
        record_event(session, run, "generation-bred", {"generation": run.generation, "parents": len(evaluated)})
        return True
    return False


def best_real_fitness(session: Session, run_id: int) -> float | None:
    return session.scalar(
        select(func.max(Individual.fitness)).where(Individual.run_id == run_id, Individual.fitness_source == FitnessSource.REAL)
    )


def _finish(session: Session, run: Run, state: RunState, reason: str) -> None:
    run.state = run.state.check_transition(state)
    run.end_reason = reason
    run.finished_at = utcnow()
    _cancel_queued_trials(session, run)
    record_event(session, run, f"run-{state.value}", {"reason": reason})


def _cancel_queued_trials(session: Session, run: Run) -> None:
    session.execute(
        update(Trial)
        .where(Trial.run_id == run.id, Trial.state == TrialState.QUEUED)
        .values(state=TrialState.CANCELLED, finished_at=utcnow())
    )


def pause_run(session: Session, run_id: int) -> Run:
    return _change_state(session, run_id, RunState.PAUSED)


def resume_run(session: Session, run_id: int) -> Run:
    return _change_state(session, run_id, RunState.RUNNING)


def cancel_run(session: Session, run_id: int) -> Run:
    """Queued trials are cancelled; trials on a robot right now are told to abort at their next heartbeat."""
    run = get_run(session, run_id, for_update=True)
    if not run.state.can_become(RunState.CANCELLED):
        raise Conflict(f"run {run_id} is {run.state.value} and cannot be cancelled")
    _finish(session, run, RunState.CANCELLED, "cancelled by operator")
    return run


def _change_state(session: Session, run_id: int, new: RunState) -> Run:
    run = get_run(session, run_id, for_update=True)
    if run.state == new:
        return run  # pausing a paused run is not an error; the answer is the same
    if not run.state.can_become(new):
        raise Conflict(f"run {run_id} is {run.state.value} and cannot become {new.value}")
    run.state = new
    record_event(session, run, f"run-{new.value}")
    return run
