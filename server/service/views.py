"""The run view and its parts: the reported bests, the race, the robot time, the surrogate's status; and the list of runs."""

from __future__ import annotations

import math

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server import schemas
from evolution.fields import restore
from evolution.registry import optimizer_class
from evolution.surrogate import kendall_tau
from server.service.batches import storing_progress
from server.service.estimates import ReportedBest, noise_free_genomes, reported_bests, run_estimates, trial_values
from server.service.individual_views import genome_measurements
from server.service.run_rows import RunKind, run_kind
from server.service.remeasurements import remeasurement_counts
from server.service.robots import archived_filter
from server.service.errors import NotFound
from server.store.models import Individual, Lease, Run, Trial
from server.store.states import RaceState, FitnessSource, IndividualPurpose, TrialState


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
        fitness_unit=rk.kind.fitness_unit(rk.options),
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
        remeasured=remeasured_genomes(session, run, rk) if remeasured.done else [],
        race=race_view(rk, run),
        trials=schemas.TrialCounts(**{state.value: n for state, n in counts.items()}),
        real_trials=done_trials,
        budget_used=done_trials - remeasured.done,
        robot_seconds=robot_seconds(session, run),
        individuals_bred=bred,
        storing=schemas.BatchStoring(stored=progress[0], of=progress[1]) if (progress := storing_progress(session, run)) else None,
        surrogate=surrogate_status(session, run),
        created_at=run.created_at,
        finished_at=run.finished_at,
        archived_at=run.archived_at,
        config=run.config,
    )


def best_view(rk: RunKind, best: ReportedBest | None, measured_by: list[schemas.Measurement] | None = None) -> schemas.BestIndividual | None:
    if best is None:
        return None
    e = best.estimate
    stderr, interval = _spread(e, best.noise_free)
    return schemas.BestIndividual(
        individual_id=best.individual.id,
        generation=best.individual.generation,
        genome=rk.genome_value(e.key),
        fitness=best.best_trial,
        trials=e.trials,
        mean=e.mean,
        stderr=stderr,
        estimate=e.estimate,
        interval_95=interval,
        measured_by=measured_by,
    )


def remeasured_genomes(session: Session, run: Run, rk: RunKind) -> list[schemas.RemeasuredGenome]:
    """The operator's re-measurements, genome by genome: their values, and the estimate without them (before) and with them (after).

    "Before" is estimated from the run's trials less the re-measurements, so
    it is what the run believed of the genome had they never been measured.
    """
    rows = session.execute(
        select(Trial.id, Individual.genome, Trial.fitness)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run.id, Trial.state == TrialState.DONE, Individual.purpose == IndividualPurpose.VERIFY)
        .order_by(Trial.id)
    ).all()
    noise_free = noise_free_genomes(session, run.id, {genome for _trial_id, genome, _fitness in rows})
    remeasured_ids = {trial_id for trial_id, _genome, _fitness in rows}
    without: dict[str, list[float]] = {}
    for trial_id, genome, value in trial_values(session, run):
        if trial_id not in remeasured_ids:
            without.setdefault(genome, []).append(value)
    before = run_estimates(session, run, measurements=without) if without else {}
    after = run_estimates(session, run)
    values: dict[str, list[float]] = {}
    for _trial_id, genome, fitness in rows:
        values.setdefault(genome, []).append(fitness)
    return [
        schemas.RemeasuredGenome(
            individual_id=_named_individual(session, run.id, key),
            genome=rk.genome_value(key),
            values=measured,
            before=_figures(before.get(key), noise_free[key]),
            after=_figures(after[key], noise_free[key]),
        )
        for key, measured in values.items()
    ]


def _figures(e, noise_free: bool) -> schemas.EstimateFigures | None:
    if e is None:
        return None
    stderr, interval = _spread(e, noise_free)
    return schemas.EstimateFigures(trials=e.trials, mean=e.mean, stderr=stderr, estimate=e.estimate, interval_95=interval)


def _spread(e, noise_free: bool) -> tuple[float | None, tuple[float, float] | None]:
    """A genome's shown standard error and 95 % interval: only where they mean something (issue 28), not over one trial nor on trials declared noise-free."""
    stderr = e.stderr if e.trials >= 2 and not noise_free and math.isfinite(e.stderr) else None
    return stderr, interval_95(e.mean, stderr, e.noise_dof)


def interval_95(mean: float, stderr: float | None, noise_dof: int) -> tuple[float, float] | None:
    """A genome's mean ± Student's t (97.5 %, the run's noise's degrees of freedom) standard errors: its true mean's 95 % interval.

    Around the mean, not the estimate: stderr is the mean's (sigma over the
    root of its trials); a shrunk or LWR estimate is another, biased number.
    A bare "± stderr" beside the estimate was a 68 % band, which people read
    as a 95 % one (issue 26).  t and not 1.96: the noise is pooled over as
    few as three repeats early in a run (evolution/noise.py), where t is 3.18.
    """
    if stderr is None or stderr <= 0 or noise_dof < 1:  # a spread of 0 is no grounds for certainty
        return None
    from scipy.special import stdtrit  # Student's t quantile; scipy.special, not scipy.stats: 0.3 s to import, not 0.8

    half = float(stdtrit(noise_dof, 0.975)) * stderr
    return mean - half, mean + half


def _named_individual(session: Session, run_id: int, key: str) -> int:
    """The first search individual that carried the genome, else the first of any purpose (a re-measured one)."""
    ids = session.execute(
        select(Individual.id, Individual.purpose).where(Individual.run_id == run_id, Individual.genome == key).order_by(Individual.id)
    ).all()
    return next((i for i, purpose in ids if purpose == IndividualPurpose.SEARCH), ids[0][0])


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


def list_runs(session: Session, archived: str = "exclude") -> list[schemas.RunView]:
    """Oldest first; ``archived``: exclude (the default list), include or only the archived runs."""
    return [run_view(session, run) for run in session.scalars(archived_filter(select(Run).order_by(Run.id), Run.archived_at, archived)).all()]


def pose_card_view(run: Run) -> schemas.PoseCardView:
    """The run's pose card with its arena; NotFound for a run without one."""
    rk = run_kind(run)
    card = rk.pose_card()
    if card is None:
        raise NotFound(f"run {run.id} has no pose card (its start_pose has no pose_card)")
    return schemas.PoseCardView(
        run_id=run.id,
        marks=[schemas.PoseMarkView(**mark.as_dict()) for mark in card],
        arena=rk.kind.arena(rk.options),
    )
