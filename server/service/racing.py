"""The racing finale: successive halving of the best candidates by estimate, with the budget's share the search left (``noise.race_fraction``).

Its state is typed (``server.store.states.RaceState``), stored in ``runs.noise_state["race"]``.
"""

from __future__ import annotations


from sqlalchemy import func, select
from sqlalchemy.orm import Session

from evolution.direction import Direction
from evolution.noise import GenomeEstimate, halving_schedule, reported_order
from server.service.estimates import noise_settings, run_estimates
from server.store.models import Individual, Run, Trial
from server.store.states import IndividualPurpose, RacePhase, RaceState, RunState, TrialState

from server.service.run_rows import trial_seed, add_extra_trials, cancel_queued_trials, committed_trials, finish_run, give_up_queued_remeasurements, next_batch_bound, race_of, record_event, run_kind, save_race, search_budget


def start_race(session: Session, run: Run, why: str) -> None:
    """The search is over (its budget is spent, or the optimizer stopped): race the best candidates by estimate."""
    settings = noise_settings(run)
    ranked = reported_order(run_estimates(session, run), run.direction)
    # Its share of the budget, and what the search left that no batch could use; a search
    # that stopped early (its generation limit) does not hand all the rest to the finale.
    budget = run.config["max_real_trials"]
    share = budget - search_budget(run)
    available = min(budget - committed_trials(session, run), share + next_batch_bound(session, run))
    schedule = halving_schedule(min(settings.race_candidates, len(ranked)), available)
    if len(ranked) < 2 or not schedule or schedule[0].survivors < 2:
        finish_run(session, run, RunState.COMPLETED, f"{why}; no racing finale: {len(ranked)} measured genome(s), {available} trial(s) left")
        return
    survivors = [e.key for e in ranked[: schedule[0].survivors]]
    cancel_queued_trials(session, run, purpose=IndividualPurpose.SEARCH)  # a steady-state search may have offspring queued
    # Re-measurements asked before the finale would be leased during it, ahead of its rounds, and tip them.
    if given_up := give_up_queued_remeasurements(session, run):
        record_event(session, run, "remeasure-given-up", {"trials": given_up, "why": "the racing finale measures its survivors alike"})
    race = RaceState(RacePhase.RACING, 0, [[r.survivors, r.trials_each] for r in schedule], survivors, available, why)
    save_race(run, race)
    record_event(session, run, "race-started", {"why": why, "budget": available, "rounds": len(schedule), "candidates": len(survivors)})
    _enqueue_race_round(session, run, race)


# The "generation" of the finale's common start poses in trial_seed: far above any run's own.
COMMON_POSE_GENERATION = 1_000_000_000


def _enqueue_race_round(session: Session, run: Run, race: RaceState) -> None:
    survivors, each = race.schedule[race.round]
    keys = [key for key in race.survivors[:survivors] for _ in range(each)]
    seeds = None
    if noise_settings(run).race_poses == "common" or run_kind(run).pose_card_marks is not None:
        # Every survivor of the round starts from the same poses: their comparison is paired, and the
        # pose's share of the noise (a wedge from a bad start) falls on all of them alike.  On a pose card
        # the seeds pick the marks (robot_kinds.base.mark_of_trial), so the survivors share marks too.
        seeds = [trial_seed(run.seed, COMMON_POSE_GENERATION, race.round, j) for _key in race.survivors[:survivors] for j in range(each)]
    add_extra_trials(session, run, keys, IndividualPurpose.RACE, None, f"race-round-{race.round}", trial_seeds=seeds)


def race_step(session: Session, run: Run) -> None:
    """A round of the finale is in: keep the better half by estimate, and measure them, or name the winner."""
    race = race_of(run)
    estimates = run_estimates(session, run)
    if noise_settings(run).race_rank == "race-trials":
        ranked = _rank_by_race_trials(session, run, race.survivors, estimates)
    else:
        ranked = _rank_keys(race.survivors, estimates, run.direction)
    race.round += 1
    if race.round < len(race.schedule):
        race.survivors = ranked[: race.schedule[race.round][0]]
        save_race(run, race)
        _enqueue_race_round(session, run, race)
        return
    winner = estimates[ranked[0]]
    race.phase = race.phase.check_transition(RacePhase.DECIDED)
    race.round = len(race.schedule) - 1
    race.survivors, race.winner = ranked[:1], winner.key
    # Re-measurements measured after this trial overrule the verdict (estimates.reported_bests).
    race.last_trial_id = session.scalar(select(func.max(Trial.id)).where(Trial.run_id == run.id))
    save_race(run, race)
    record_event(session, run, "race-decided", {"estimate": winner.estimate, "trials": winner.trials, "mean": winner.mean})
    finish_run(
        session,
        run,
        RunState.COMPLETED,
        f"{race.started_after}; racing finale decided: estimate {winner.estimate:.6g} (mean {winner.mean:.6g} over {winner.trials} real trials)",
    )


def _rank_by_race_trials(session: Session, run: Run, keys: list[str], estimates: dict[str, GenomeEstimate]) -> list[str]:
    """By the mean of each survivor's own finale trials; with common poses, over the same poses for all of them.

    A survivor none of whose finale trials came back ranks by its estimate, after those that have some.
    """
    rows = session.execute(
        select(Individual.genome, func.avg(Trial.fitness))
        .join(Trial, Trial.individual_id == Individual.id)
        .where(Individual.run_id == run.id, Individual.purpose == IndividualPurpose.RACE, Trial.state == TrialState.DONE, Individual.genome.in_(keys))
        .group_by(Individual.genome)
    ).all()
    race_mean = {genome: float(mean) for genome, mean in rows}
    measured = sorted((k for k in keys if k in race_mean), key=lambda k: -run.direction.sign * race_mean[k])
    return measured + [k for k in _rank_keys(keys, estimates, run.direction) if k not in race_mean]


def _rank_keys(keys: list[str], estimates: dict[str, GenomeEstimate], direction: Direction) -> list[str]:
    # A survivor whose every race trial failed still has its earlier trials, so it is always in the estimates.
    return [e.key for e in reported_order({k: estimates[k] for k in keys if k in estimates}, direction)]

