"""A run's real trials pooled per genome, its estimates, and its reported best (read side of noise-aware evolution).

The arithmetic is in the pure core (``evolution/noise.py``); this
module only fetches a run's real trials and hands them over.  Both the run
service (selection on the estimate, re-measurement, the racing finale) and
the views (the reported best) ask here, so every place agrees on what a
genome is worth.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from robot_kinds import get_kind
from evolution.fields import restore
from evolution.noise import NOISE_PRESETS, GenomeEstimate, NoiseSettings, RobotTrial, calibrate, estimate_genomes, reported_order
from server.store.models import Individual, Run, Trial, TrialEvent
from evolution.direction import Direction
from server.store.states import RaceState, FitnessSource, IndividualPurpose, TrialState

log = logging.getLogger("evohil.runs")

# Runs written before noise-aware evolution have no "noise" key: they keep the seed's behaviour.
LEGACY_NOISE = "off"


def noise_settings(run: Run) -> NoiseSettings:
    stored = run.config.get("noise")
    return restore(NoiseSettings, stored) if stored else NOISE_PRESETS[LEGACY_NOISE]


def real_measurements(session: Session, run: Run) -> dict[str, list[float]]:
    """Genome key -> every fitness a robot measured for it in this run, keys in order of their first trial.

    Pooled over every individual that carried the genome (search,
    re-measurement, race); the only data estimates and the surrogate learn
    from.  Reference trials only calibrate: they are left out, and with
    calibration on every value has its robot's drift taken out.
    """
    measured: dict[str, list[float]] = {}
    for _trial_id, genome, value in trial_values(session, run):
        measured.setdefault(genome, []).append(value)
    return measured


def trial_values(session: Session, run: Run) -> list[tuple[int, str, float]]:
    """(trial id, genome key, value) of the run's real trials in trial order, references left out; calibrated when the run calibrates."""
    settings = noise_settings(run)
    if not settings.calibrates:
        rows = session.execute(
            select(Trial.id, Individual.genome, Trial.fitness)
            .join(Individual, Trial.individual_id == Individual.id)
            .where(Trial.run_id == run.id, Trial.state == TrialState.DONE, Individual.purpose != IndividualPurpose.REFERENCE)
            .order_by(Trial.id)
        ).all()
        return [(trial_id, genome, fitness) for trial_id, genome, fitness in rows]
    rows = session.execute(
        select(Trial.id, Individual.genome, Trial.fitness, Trial.robot_id, Individual.purpose)
        .join(Individual, Trial.individual_id == Individual.id)
        .where(Trial.run_id == run.id, Trial.state == TrialState.DONE)
        .order_by(Trial.finished_at, Trial.id)  # a robot's sequence is the order it finished its trials in
    ).all()
    sequence: dict[int, int] = {}
    records = []
    for _trial_id, _genome, fitness, robot_id, purpose in rows:
        records.append(RobotTrial(robot_id or 0, sequence.get(robot_id, 0), fitness, purpose == IndividualPurpose.REFERENCE))
        sequence[robot_id] = sequence.get(robot_id, 0) + 1
    values = calibrate(records, settings.calibration, float(settings.calibrate_every))
    kept = [(row[0], row[1], value) for row, record, value in zip(rows, records, values) if not record.reference]
    return sorted(kept)  # trial order, as the uncalibrated path


ESTIMATES_CACHE_KEY = "estimates_cache"  # Session.info key: the process's computed estimates (Database.estimates_cache)


def run_estimates(
    session: Session, run: Run, measurements: dict[str, list[float]] | None = None, settings: NoiseSettings | None = None
) -> dict[str, GenomeEstimate]:
    """Every measured genome's estimate, by the run's noise settings (or ``settings``).

    Computed once per set of real trials: a run's estimates are a function of
    its done trials alone (their values, genomes, robots and order never change
    once done, and a trial never leaves done), so the count of them keys the
    process's cache.  One conductor's pass asks up to four times (what it
    tells, the target, re-measurements, the finale) and the page once per
    view; with LWR each is an O(n²) fit.  The caller must not change the dict.
    """
    settings = noise_settings(run) if settings is None else settings
    cache = session.info.get(ESTIMATES_CACHE_KEY) if measurements is None else None
    key = (run.id, repr(settings), _done_trials(session, run.id)) if cache is not None else None
    if key is not None and (known := cache.peek(key)) is not None:
        return known
    measurements = real_measurements(session, run) if measurements is None else measurements
    options = run.config.get("kind_options", {})
    kind = get_kind(run.robot_kind)
    if settings.estimate in ("lwr", "outcome"):  # the models over the kind's genome distance ('outcome' also splits failed trials off)
        estimates = estimate_genomes(measurements, settings, kind.genome_space(options), kind.surrogate_distance(options), kind.failed_trial_at_most(options))
    else:
        estimates = estimate_genomes(measurements, settings)
    if key is not None:
        cache.put(key, estimates)
    return estimates


def _done_trials(session: Session, run_id: int) -> int:
    return session.scalar(select(func.count()).select_from(Trial).where(Trial.run_id == run_id, Trial.state == TrialState.DONE))


@dataclass(frozen=True)
class ReportedBest:
    estimate: GenomeEstimate
    best_trial: float  # its best single trial
    individual: Individual  # the individual of its best trial (single-trial report), else the first that measured it
    noise_free: bool = False  # every trial of it came from a backend that declared it added no noise: no interval to show


def declared_noise_sd(raw: dict | None) -> float | None:
    """The measurement noise a backend says it added to a trial (its raw's ``noise_sd``, issue 28); None when it says nothing.

    A simulator knows the noise it adds and declares it; a real robot's noise is
    not known per trial, and its raw says nothing.
    """
    value = (raw or {}).get("noise_sd")
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) and value >= 0 else None


def confirmed_target_value(session: Session, run: Run) -> float | None:
    """With noise off: the best single trial that reaches the run's target and that its backend declared noise-free.

    A single trial that carries the noise its backend added cannot confirm a
    target (issue 28: Rosenbrock "reached" 1e-6 at -0.0015, a value the
    function cannot take), and noise off measures nothing twice; the first such
    trial is recorded as a ``target-unconfirmed`` event that says what to do.
    Trials that declare nothing (a real robot's) count, as the seed's did.
    """
    target = run.target_fitness
    reaches = Trial.fitness >= target if run.direction is Direction.MAXIMIZE else Trial.fitness <= target
    rows = session.execute(
        select(Trial.id, Trial.fitness, Trial.raw_result)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run.id, Trial.state == TrialState.DONE, Individual.purpose != IndividualPurpose.REFERENCE, reaches)
        .order_by(Trial.id)
    ).all()
    confirmed = [fitness for _id, fitness, raw in rows if not declared_noise_sd(raw)]
    if confirmed:
        return max(confirmed, key=lambda v: run.direction.sign * v)
    if rows and not _recorded(session, run, TARGET_UNCONFIRMED):
        from server.service.run_rows import record_event  # run_rows imports this module

        trial_id, fitness, raw = rows[0]
        sd = declared_noise_sd(raw)
        why = (f"trial {trial_id} measured {fitness:g}, past the target {target:g}, but its backend adds noise (sd {sd:g}) and the run's noise "
               f"handling is off, which never measures a genome twice: not counted as reaching the target. Measure without noise, "
               f"or give the run noise handling (\"noise\": \"estimate\" or \"smoothed\") and a target the noise allows")
        log.warning("run %d: %s", run.id, why)
        record_event(session, run, TARGET_UNCONFIRMED, {"trial_id": trial_id, "fitness": fitness, "noise_sd": sd, "why": why})
    return None


TARGET_UNCONFIRMED = "target-unconfirmed"


def _recorded(session: Session, run: Run, event: str) -> bool:
    return session.scalar(select(TrialEvent.id).where(TrialEvent.run_id == run.id, TrialEvent.event == event).limit(1)) is not None


def reported_bests(session: Session, run: Run) -> tuple[str | None, ReportedBest | None, ReportedBest | None, ReportedBest | None]:
    """(basis, reported, best single trial, best estimate) of a run; ``None`` parts before any real trial."""
    measurements = real_measurements(session, run)
    if not measurements:
        return None, None, None, None
    estimates = run_estimates(session, run)  # the cache's, once the same trials were estimated before
    sign = run.direction.sign
    # The seed's report: the individual with the luckiest single trial, the earliest on a tie.
    best_first = Individual.fitness.desc() if run.direction is Direction.MAXIMIZE else Individual.fitness.asc()
    luckiest = session.scalars(
        select(Individual)
        .where(Individual.run_id == run.id, Individual.fitness_source == FitnessSource.REAL, Individual.purpose != IndividualPurpose.REFERENCE)
        .order_by(best_first, Individual.id)
        .limit(1)
    ).first()
    single_key = luckiest.genome
    estimate_key = reported_order(estimates, run.direction)[0].key
    settings = noise_settings(run)
    race = RaceState.of(run.noise_state)
    winner = race.winner if race is not None else None
    if winner is not None and winner in estimates and _remeasured_by_operator(session, run.id, after_trial_id=race.last_trial_id):
        basis, reported_key = "estimate", estimate_key  # what the operator's re-measurements showed, pooled, overrules the verdict
    elif winner is not None and winner in estimates:
        basis, reported_key = "race", winner
    elif settings.report == "estimate":
        basis, reported_key = "estimate", estimate_key
    else:
        basis, reported_key = "single-trial", single_key
    keys = {single_key, estimate_key, reported_key}
    carriers = _measured_by(session, run.id, keys)

    def shown(key: str) -> Individual:
        # A genome is named by the first of the optimizer's individuals that measured it, else the first
        # that carried it (a predicted one), and only else by a trial the run service or the operator
        # added, whose generation is the one it was asked in, whatever the genome's age.
        measured = [individual for individual, _fitness, _raw in carriers[key]]
        searched = next((i for i in measured if i.purpose == IndividualPurpose.SEARCH), None)
        return searched or _first_search_individual(session, run.id, key) or measured[0]  # the query only in that rare case

    # The single-trial report names the individual whose trial it was, if it is the optimizer's own.
    luckiest_shown = luckiest if luckiest.purpose == IndividualPurpose.SEARCH else shown(single_key)

    def make(key: str) -> ReportedBest:
        best_trial = max(measurements[key], key=lambda v: sign * v)
        individual = luckiest_shown if key == single_key and basis == "single-trial" else shown(key)
        return ReportedBest(estimates[key], best_trial, individual, noise_free(key))

    def noise_free(key: str) -> bool:
        return _noise_free(carriers[key])

    single = ReportedBest(estimates[single_key], max(measurements[single_key], key=lambda v: sign * v), luckiest_shown, noise_free(single_key))
    return basis, make(reported_key), single, make(estimate_key)


def _remeasured_by_operator(session: Session, run_id: int, after_trial_id: int | None) -> bool:
    """Whether the operator's re-measurements (POST .../remeasure) have measured anything since the race was decided (its last trial's id;
    None for a race decided before that was kept): the run then reports by the estimate, which pools them, as the finale's verdict alone
    would not.  Those measured before the finale were pooled in its ranking already."""
    query = (
        select(Trial.id)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run_id, Trial.state == TrialState.DONE, Individual.purpose == IndividualPurpose.VERIFY)
    )
    if after_trial_id is not None:
        query = query.where(Trial.id > after_trial_id)
    return session.scalar(query.limit(1)) is not None


def _first_search_individual(session: Session, run_id: int, key: str) -> Individual | None:
    """The first of the optimizer's individuals that carried the genome, measured or not."""
    return session.scalars(
        select(Individual)
        .where(Individual.run_id == run_id, Individual.genome == key, Individual.purpose == IndividualPurpose.SEARCH)
        .order_by(Individual.id)
        .limit(1)
    ).first()


def noise_free_genomes(session: Session, run_id: int, keys: set[str]) -> dict[str, bool]:
    """Whether every real trial of each genome came from a backend that declared it added no noise: no interval to show for it."""
    carriers = _measured_by(session, run_id, keys)
    return {key: _noise_free(carriers.get(key, [])) for key in keys}


def _noise_free(carried: list[tuple[Individual, float, dict | None]]) -> bool:
    return all(declared_noise_sd(raw) == 0 for _individual, _fitness, raw in carried)


def _measured_by(session: Session, run_id: int, keys: set[str]) -> dict[str, list[tuple[Individual, float, dict | None]]]:
    """Genome key -> (individual, fitness, raw result) of each of its real trials, in trial order."""
    rows = session.execute(
        select(Individual, Trial.fitness, Trial.raw_result)
        .join(Trial, Trial.individual_id == Individual.id)
        .where(Individual.run_id == run_id, Individual.genome.in_(keys), Individual.purpose != IndividualPurpose.REFERENCE, Trial.state == TrialState.DONE)
        .order_by(Trial.id)
    ).all()
    carriers: dict[str, list[tuple[Individual, float, dict | None]]] = {}
    for individual, fitness, raw in rows:
        carriers.setdefault(individual.genome, []).append((individual, fitness, raw))
    return carriers
