"""The sampling plan: which individuals of a batch get a real trial, the rest predicted by the LWR surrogate; twins share a measurement.

Adaptive k (``sampling.adaptive``) measures more of a batch while the
model ranks it poorly; ``more_real_trials_wanted`` only reads, so the
conductor's rehearsal can decide the same as the write transaction.
"""

from __future__ import annotations


from sqlalchemy import select
from sqlalchemy.orm import Session

from evolution.sampling import GenerationPlan, acquisition_order, next_adaptive_batch
from server.store.models import Individual, Run, Trial
from server.store.states import FitnessSource, IndividualStatus, TrialState

from server.service.run_rows import enqueue_first_trials, enqueue_trial, record_event, sampling_settings


def apply_plan(session: Session, run: Run, individuals: list[Individual], plan: GenerationPlan) -> None:
    for index, (mean, _error) in plan.predicted.items():
        individuals[index].predicted_fitness = mean
    enqueue_first_trials(session, run, [individuals[index] for index in plan.real])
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


def settle_twins(session: Session, individual: Individual, late: bool = False) -> None:
    """Copies of a genome in the same batch wait for its one measurement, then share it.

    ``late``: the measurement came after its trial had failed, when the twins
    were already given up with it; those not yet told share it too.
    """
    waiting = [IndividualStatus.PENDING, IndividualStatus.GIVEN_UP] if late else [IndividualStatus.PENDING]
    twins = session.scalars(
        select(Individual).where(
            Individual.run_id == individual.run_id,
            Individual.batch == individual.batch,
            Individual.genome == individual.genome,
            Individual.status.in_(waiting),
            Individual.told.is_(False),
            Individual.id != individual.id,
            ~select(Trial.id).where(Trial.individual_id == Individual.id).exists(),
        )
    ).all()
    for twin in twins:
        if individual.status == IndividualStatus.GIVEN_UP:
            twin.status = IndividualStatus.GIVEN_UP
        else:
            _set_fitness(twin, individual.fitness, individual.fitness_source, individual.fitness_trials)


def more_real_trials_wanted(session: Session, run: Run, individuals: list[Individual]) -> tuple[list[Individual], int]:
    """Adaptive k: while the model ranks this batch poorly, the next ones in model order to measure, and the
    (prediction, measurement) pairs it judged by; reads only."""
    settings = sampling_settings(run)
    if not (settings.enabled and settings.adaptive):
        return [], 0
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
    for index in acquisition_order(predicted, list(predicted), run.direction):
        if by_index[index].genome not in genomes_seen:  # one trial per genome; copies become twins
            genomes_seen.add(by_index[index].genome)
            remaining.append(index)
    return [by_index[index] for index in next_adaptive_batch(pairs, remaining, settings)], len(pairs)


def request_more_real_trials(session: Session, run: Run, individuals: list[Individual]) -> bool:
    """Adaptive k: queue the trials ``more_real_trials_wanted`` chose; False if it chose none."""
    wanted, pairs = more_real_trials_wanted(session, run, individuals)
    if not wanted:
        return False
    predicted_only = [i for i in individuals if i.fitness_source == FitnessSource.PREDICTED]
    for measured in wanted:
        enqueue_trial(session, run, measured, copy=0)
        for individual in predicted_only:
            if individual.genome == measured.genome:  # the measured one, and its twins waiting for it
                individual.fitness, individual.fitness_source, individual.status = None, None, IndividualStatus.PENDING
    record_event(session, run, "adaptive-more-real", {"generation": individuals[0].generation, "added": len(wanted), "pairs": pairs})
    return True

