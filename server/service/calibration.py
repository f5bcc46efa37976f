"""Drift calibration: a robot's trial of the run's reference genome every ``noise.calibrate_every`` trials, pinned to that robot."""

from __future__ import annotations


from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.service.estimates import noise_settings
from server.store.models import Individual, Robot, Run, Trial
from server.store.states import IndividualPurpose, TrialState

from server.service.run_rows import add_extra_trials, committed_trials, race_of, record_event, run_kind, search_budget


def calibrate_robot(session: Session, run: Run, robot: Robot, after: IndividualPurpose = IndividualPurpose.SEARCH) -> None:
    """After a robot's result: queue it a reference trial when its last one is calibrate_every trials ago (or it has none).

    The reference trial is pinned to the robot and leased before anything
    else it could take.  It costs a trial of the search's budget, so none is
    queued once that budget is spent, nor during the racing finale (whose
    rounds measure every survivor on the robots of the moment alike).
    """
    settings = noise_settings(run)
    if not settings.calibrates or run.state.is_finished() or race_of(run) is not None:
        return
    if after == IndividualPurpose.VERIFY:  # the operator's re-measurement: the reference it would call for is the budget's
        return
    budget = search_budget(run)
    if budget is not None and committed_trials(session, run) + 1 > budget:
        return
    references = (
        select(Trial.state, Trial.finished_at)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run.id, Individual.purpose == IndividualPurpose.REFERENCE, Trial.pinned_robot_id == robot.id)
    )
    rows = session.execute(references).all()
    if any(state in (TrialState.QUEUED, TrialState.LEASED) for state, _at in rows):
        return
    last = max((at for state, at in rows if state == TrialState.DONE), default=None)
    if last is not None:
        # The operator's re-measurements are not counted: the references they would call for would be charged to the budget.
        since = session.scalar(
            select(func.count())
            .select_from(Trial)
            .join(Individual, Individual.id == Trial.individual_id)
            .where(
                Trial.run_id == run.id,
                Trial.robot_id == robot.id,
                Trial.state == TrialState.DONE,
                Trial.finished_at > last,
                Individual.purpose != IndividualPurpose.VERIFY,
            )
        )
        if since < settings.calibrate_every:
            return
    else:
        since = None
    key = run_kind(run).space.key(run_kind(run).space.validate(settings.reference_genome))
    add_extra_trials(session, run, [key], IndividualPurpose.REFERENCE, None, "reference", pinned_robot_id=robot.id)
    record_event(session, run, "reference-asked", {"robot_id": robot.id, "trials_since_last": since})

