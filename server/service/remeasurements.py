"""Re-measurements: the run's own (``noise.remeasure_per_generation``, trials of genomes with a good estimate) and the operator's (POST .../remeasure, on top of the budget)."""

from __future__ import annotations


from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server import schemas
from evolution.noise import remeasure_order
from server.service.errors import Conflict, NotFound
from server.service.estimates import noise_settings, reported_bests, run_estimates
from server.store.models import Individual, Run, Trial
from server.store.states import IndividualPurpose

from server.service.run_rows import add_extra_trials, get_run, give_up_queued_remeasurements, mark_due, race_of, record_event


def add_remeasurements(session: Session, run: Run, batch: int) -> None:
    """Re-measure the genomes with the best estimates, in the batch just asked (it is told once they are in too)."""
    settings = noise_settings(run)
    count = settings.remeasure_per_generation
    if not count:
        return
    keys = [e.key for e in remeasure_order(run_estimates(session, run), run.direction, count, settings.remeasure_pick)]
    if keys:
        add_extra_trials(session, run, keys, IndividualPurpose.REMEASURE, batch, "remeasure")
        record_event(session, run, "remeasure-asked", {"generation": run.generation, "genomes": len(keys)})


def order_remeasurements(session: Session, run_id: int, trials: int, individual_id: int | None) -> tuple[Individual, list[Trial]]:
    """Queue ``trials`` re-measurements of the reported best's genome (or of one individual's), each with a start pose of its own."""
    run = get_run(session, run_id, for_update=True)
    if run.archived_at is not None:  # its trials would run out of sight, off every list
        raise Conflict(f"run {run.id} is archived: unarchive it (evohil run unarchive {run.id}) to re-measure it")
    if individual_id is None:
        _basis, reported, _single, _estimated = reported_bests(session, run)
        if reported is None:
            raise Conflict(f"run {run.id} has no measured best yet: there is nothing to re-measure (name an individual_id to re-measure one)")
        source = reported.individual
    else:
        source = session.get(Individual, individual_id)
        if source is None or source.run_id != run.id:
            raise NotFound(f"individual {individual_id} is not in run {run.id}")
        if source.purpose == IndividualPurpose.REFERENCE:
            raise Conflict(f"individual {individual_id} is a calibration trial of the run's reference genome: it measures a robot's drift, not a candidate")
    race = race_of(run)
    if race is not None and race.racing and not run.state.is_finished():
        # Successive halving measures every survivor alike; more trials of one would tip its rounds.
        raise Conflict(f"run {run.id} is in its racing finale, which measures its survivors alike; ask once the race is decided")
    waiting = remeasurement_counts(session, run.id)
    if waiting.queued + trials > schemas.MAX_QUEUED_REMEASUREMENTS:
        raise Conflict(
            f"run {run.id} already has {waiting.queued} re-measurements queued; at most {schemas.MAX_QUEUED_REMEASUREMENTS} may wait at once "
            f"(withdraw them with DELETE /api/v1/runs/{run.id}/remeasure, or ask for fewer)"
        )
    added = add_extra_trials(session, run, [source.genome] * trials, IndividualPurpose.VERIFY, None, "operator-remeasure")
    queued = session.scalars(select(Trial).where(Trial.individual_id.in_([i.id for i in added])).order_by(Trial.id)).all()
    record_event(
        session, run, "remeasure-ordered", {"individual_id": source.id, "trials": trials, "first_trial_id": queued[0].id, "run_state": run.state.value}
    )
    return source, list(queued)


def withdraw_remeasurements(session: Session, run_id: int) -> int:
    """Cancel the operator's re-measurements waiting in the queue; those on a robot finish and count.  Returns how many were withdrawn.

    One whose last lease expired stays: that robot's late result may still
    come, and would be refused for a cancelled trial.  (One whose robot
    reported a failure has nothing more to come, and is withdrawn.)
    """
    run = get_run(session, run_id, for_update=True)
    withdrawn = give_up_queued_remeasurements(session, run, keep_awaiting_late_results=True)
    if withdrawn:
        record_event(session, run, "remeasure-withdrawn", {"trials": withdrawn})
        mark_due(session, run)  # a running run's batch of them is settled now
    return withdrawn


def remeasurement_counts(session: Session, run_id: int) -> schemas.TrialCounts:
    """The operator's re-measurements of a run, by trial state (schemas.TrialCounts)."""
    rows = session.execute(
        select(Trial.state, func.count())
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run_id, Individual.purpose == IndividualPurpose.VERIFY)
        .group_by(Trial.state)
    ).all()
    return schemas.TrialCounts(**{state.value: n for state, n in rows})

