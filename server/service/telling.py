"""Telling: what the conductor (server/service/conductor.py) does with a due run, and the hooks by which the queue makes a run due.

The queue calls two hooks: ``result_landed`` (a robot's result is stored)
and ``handle_failed_trial`` (a trial used up its attempts).  Each records
and, when the run has something to do, marks it due.  The conductor then
rehearses the tell on a read snapshot (``rehearse_tell``) and, in one write
transaction, applies the landed results' per-trial rules
(``apply_landed_results``) and tells, decides and asks (``advance_step``).

The flow for one batch:

1. ``optimizer.ask(n)`` proposes candidates; each becomes an individual
   (``number`` = the optimizer's number, ``batch`` = the ask's first number).
2. The sampling plan decides who gets a real trial; trials are queued.
3. Results settle individuals (measured, reused, predicted, or given up).
4. When every individual of a batch is settled, the batch is told in one
   ``tell``, the optimizer's asks and tells are journaled, and the run either
   ends (the optimizer's ``stop()``, ``target_fitness`` by the run's
   direction, the budget) or asks for more.
"""

from __future__ import annotations

import copy
import datetime as dt
import logging
import time
from dataclasses import dataclass
from typing import Any

from sqlalchemy import case, exists, func, select
from sqlalchemy.orm import Session

from evolution.noise import reported_order
from evolution.optimizer import Evaluation, Optimizer
from evolution.registry import optimizer_class
from server.service import optimizer_worker
from server.service.optimizer_store import JournaledOptimizer, load_optimizer, save_optimizer, tell_op
from server.service.estimates import confirmed_target_value, noise_settings, run_estimates, trial_values
from server.store.models import Individual, Robot, Run, Trial
from server.store.states import IndividualPurpose, IndividualStatus, RunState, TrialState

from server.service.batches import ask_and_enqueue, robots_that_may_measure
from server.service.calibration import calibrate_robot
from server.service.racing import race_step, start_race
from server.service.run_rows import committed_trials, enqueue_trial, finish_run, mark_due, next_batch_bound, race_of, record_event, sampling_settings, search_budget, told_fitness
from server.service.sampling_plan import more_real_trials_wanted, request_more_real_trials, settle_twins

log = logging.getLogger("evohil.runs")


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
    if individual.purpose == IndividualPurpose.SEARCH:  # only the sampling plan's own individuals have twins
        settle_twins(session, individual)
    record_event(session, run, "individual-given-up", {"individual_id": individual.id, "policy": policy, "copies": copies}, trial=trial)
    mark_due(session, run)  # its batch may be settled now: the conductor tells it


def result_landed(session: Session, run: Run, trial: Trial, individual: Individual, now: dt.datetime) -> None:
    """The queue's one hook into the run service: a robot's result is stored, the rest is the conductor's.

    The run is due when the result settles its batch (something to tell), or
    at once where per-trial rules apply (a robot's drift calibration, twins
    sharing the result); otherwise the result waits, marked, for the batch's
    last one, and a generation of 1,000 costs one conducting, not 1,000.
    """
    trial.awaiting_conductor = True
    if noise_settings(run).calibrates or sampling_settings(run).enabled or not _batch_waits(session, run, individual.batch):
        mark_due(session, run, now)


def _batch_waits(session: Session, run: Run, batch: int) -> bool:
    """Some individual of the batch still waits for a measurement."""
    return session.scalar(
        select(exists().where(Individual.run_id == run.id, Individual.batch == batch, Individual.status == IndividualStatus.PENDING))
    )


def apply_landed_results(session: Session, run: Run) -> int:
    """The per-trial rules of results the queue stored: twins share the measurement, a robot may be due a reference trial.

    In the order the robots finished them, as they would have run in the
    requests themselves.  Returns how many results were applied.
    """
    landed = session.scalars(
        select(Trial).where(Trial.run_id == run.id, Trial.awaiting_conductor.is_(True)).order_by(Trial.finished_at, Trial.id)
    ).all()
    sampling = sampling_settings(run).enabled
    for trial in landed:
        trial.awaiting_conductor = False
        individual = session.get(Individual, trial.individual_id)
        if individual.told:  # told as given up before this late result: kept and shown, never told again
            continue
        calibrate_robot(session, run, session.get(Robot, trial.robot_id), after=individual.purpose)
        if sampling and individual.purpose == IndividualPurpose.SEARCH:  # only the sampling plan makes twins
            # late=True also shares a late result with twins already given up with this individual; a twin
            # is only ever given up with its measured individual, so for an on-time result there are none.
            settle_twins(session, individual, late=True)
    return len(landed)


def advance_step(session: Session, run: Run, plan: TellPlan | None, strict: bool) -> None:
    """The conductor's advance: tell the optimizer every settled batch (as rehearsed in ``plan``), then end the run or ask for more.

    ``strict``: a batch the plan does not cover raises TellNotRehearsed
    rather than being told under the write lock.  A batch can be settled
    the moment it is asked (with ``on_duplicate: reuse`` every genome may
    have been measured before, so no result will ever arrive to move it on:
    the bench found a run stalled at generation 16 this way); that leaves
    the run due, so the next conducting rehearses and tells it.
    """
    if _advance_once(session, run, plan, strict) and _settled_batches(session, run):
        mark_due(session, run)


def _settled_batches(session: Session, run: Run) -> list[int]:
    # Called on every advance: one grouped, indexed query answers "nothing to tell yet".
    pending = func.sum(case((Individual.status == IndividualStatus.PENDING, 1), else_=0))
    return list(
        session.scalars(
            select(Individual.batch)
            .where(Individual.run_id == run.id, Individual.told.is_(False))
            .group_by(Individual.batch)
            .having(pending == 0)
            .order_by(Individual.batch)
        )
    )


def _batch_individuals(session: Session, run: Run, batch: int) -> list[Individual]:
    return list(session.scalars(select(Individual).where(Individual.run_id == run.id, Individual.batch == batch).order_by(Individual.number)).all())


def _search_of(individuals: list[Individual]) -> list[Individual]:
    return [i for i in individuals if i.purpose == IndividualPurpose.SEARCH]


@dataclass
class TellPlan:
    """Batches told to a run's live optimizer outside the write transaction (the conductor's rehearsal).

    A slow ``tell`` (a model-based optimizer's fit) then holds no write lock:
    the write transaction takes the told optimizer if the run's optimizer is
    still in the state the rehearsal started from and the same batches are
    still settled with the same outcomes (``_fingerprint``), and tells the
    batches settled since itself.  The values told are those of the
    rehearsal's snapshot, as if the conductor had written at that moment.
    """

    run_id: int
    state_id: str
    batches: list[tuple[int, tuple]]  # (batch, fingerprint of its search individuals), in telling order
    tells: list[dict[str, Any]]  # the journal's record of them (optimizer_store.tell_op)
    optimizer: Optimizer | None
    tell_seconds: float = 0.0
    failure: Exception | None = None  # what the optimizer raised in the rehearsal (its state is then unusable)

    def started_from(self, run: Run) -> bool:
        """The run's optimizer is still in the state this rehearsal told."""
        return self.run_id == run.id and self.state_id == run.optimizer_state_id


def _fingerprint(search: list[Individual]) -> tuple:
    return tuple((i.id, i.status.value, i.fitness, i.fitness_source.value if i.fitness_source else None) for i in search)


def rehearse_tell(session: Session, run: Run, live_optimizers: Any, keep_original: bool = False) -> TellPlan | None:
    """Tell the run's optimizer its settled batches, reading only (a read session will do); None if there is nothing to tell.

    The live optimizer is taken out of ``live_optimizers`` and told: the plan
    owns it.  If the write transaction cannot use the plan, the optimizer is
    rebuilt from the database, which replays up to SNAPSHOT_EVERY_OPS asks
    and tells; ``keep_original`` (for an optimizer whose tell is slow) tells
    a copy instead and leaves the original in the cache.  A batch that
    adaptive sampling answers with more real trials is not told, as
    ``_advance_once`` decides on the same rows.
    """
    if run.state.is_finished() or run.optimizer_state_id is None or run.storing_ask_first is not None:
        return None
    told = []
    for batch in _settled_batches(session, run):
        search = _search_of(_batch_individuals(session, run, batch))
        if search and not more_real_trials_wanted(session, run, search)[0]:
            told.append((batch, search))
    if not told:
        return None
    optimizer = load_optimizer(session, run, live_optimizers)
    if keep_original:
        live_optimizers.put((run.id, run.optimizer_state_id), optimizer)
        if not optimizer.slow_tell:  # the worker tells a copy of its own (tell_and_prepare)
            optimizer = copy.deepcopy(optimizer)
    batches = [(batch, _fingerprint(search)) for batch, search in told]
    tells = [[Evaluation(i.number, value) for i, value in zip(search, _told_values(session, run, search))] for _batch, search in told]
    # Prepared for as many as all the run's robots: results land while the rehearsal runs, so the
    # robots free at the write transaction's ask are more than those free now (beside a gp-bo run,
    # preparing for the free ones left three of four points to be chosen under the write lock).
    ahead = robots_that_may_measure(session, run)
    started = time.perf_counter()
    try:
        if optimizer.slow_tell:  # a model's fit: in the worker process, away from the robots' requests
            optimizer = optimizer_worker.tell_and_prepare(optimizer, tells, ahead)
        else:
            for evaluations in tells:
                optimizer.tell(evaluations)
            optimizer.prepare(ahead)
    except OPTIMIZER_FAILURES as exc:  # the write transaction ends the run with it, as if it had told
        return TellPlan(run.id, run.optimizer_state_id, batches, [], None, failure=exc)
    return TellPlan(run.id, run.optimizer_state_id, batches, [tell_op(e) for e in tells], optimizer, time.perf_counter() - started)


class TellNotRehearsed(Exception):
    """The conductor's write transaction would have to tell a batch its rehearsal did not (a result landed in between).

    Raised instead of telling under the write lock; the conductor rolls back and rehearses again.
    """


def _told_optimizer(
    session: Session, run: Run, told: list[tuple[int, list[Individual]]], plan: TellPlan | None, strict: bool = False
) -> JournaledOptimizer:
    """The run's optimizer told these batches: the rehearsal's where it still holds, the rest told here (``strict``: raise instead)."""
    planned = len(plan.batches) if plan is not None else 0
    if plan is not None and plan.started_from(run) and [(batch, _fingerprint(search)) for batch, search in told[:planned]] == plan.batches:
        if plan.failure is not None:
            raise plan.failure
        optimizer, rest = JournaledOptimizer(plan.optimizer, plan.tells), told[planned:]
    else:
        optimizer, rest = None, told
    if rest and strict:
        raise TellNotRehearsed(f"run {run.id}: batches {[batch for batch, _ in rest]} settled after the rehearsal")
    if optimizer is None:
        optimizer = JournaledOptimizer(load_optimizer(session, run))
    for _batch, search in rest:
        optimizer.tell([Evaluation(i.number, value) for i, value in zip(search, _told_values(session, run, search))])
    return optimizer


def _advance_once(session: Session, run: Run, plan: TellPlan | None = None, strict: bool = False) -> bool:
    """Tell, then end or ask (advance_step); True if it asked for a batch to look at again."""
    if run.state.is_finished() or run.storing_ask_first is not None:  # the conductor stores the rest of that ask first
        return False
    batches = _settled_batches(session, run)
    if strict and plan is not None and plan.started_from(run):
        # Batches settled after the rehearsal wait for the next conducting (the run stays due), so
        # that a slow tell is never made under the write lock however fast the results come in.
        rehearsed = {batch for batch, _ in plan.batches}
        if rehearsed <= set(batches) and any(b not in rehearsed for b in batches):
            batches = [b for b in batches if b in rehearsed]
            mark_due(session, run)
    if not batches:
        return False
    optimizer, race_round_in = None, False
    try:
        with session.begin_nested():  # an optimizer failure undoes its half-done batch, nothing else
            told: list[tuple[int, list[Individual]]] = []
            for batch in batches:
                individuals = _batch_individuals(session, run, batch)
                search = _search_of(individuals)
                if search and request_more_real_trials(session, run, search):
                    continue
                for individual in individuals:
                    individual.told = True  # the optimizer hears of its own; the others are the run service's
                if not search:
                    race_round_in = race_round_in or any(i.purpose == IndividualPurpose.RACE for i in individuals)
                    continue
                told.append((batch, search))
            if told:
                optimizer = _told_optimizer(session, run, told, plan, strict)
            if race_round_in and (race := race_of(run)) is not None and race.racing:
                race_step(session, run)
            if optimizer is None and _steady_state_waits_for_nothing(session, run):
                # Only a service-added trial (a calibration reference) settled, while a
                # steady-state search has nothing out: it asked 0 while that trial held
                # the robot, so nothing else would ever ask it again.
                optimizer = JournaledOptimizer(load_optimizer(session, run))
            if optimizer is None:
                return False
            # A search result that comes in during the racing finale is told (the
            # optimizer's record stays whole) but asks for nothing: the search is over.
            asked = _decide(session, run, optimizer) if race_of(run) is None else False
    except OPTIMIZER_FAILURES as exc:
        # The optimizer cannot go on (pycma diverged, a replay did not match):
        # the result that got here is kept, the run ends with the reason.
        log.exception("run %d: optimizer %s failed", run.id, run.optimizer)
        finish_run(session, run, RunState.FAILED, f"optimizer {run.optimizer} failed: {type(exc).__name__}: {exc}")
        return False
    save_optimizer(session, run, optimizer)  # in the conductor's transaction, with the batch it told and the one it asked
    return asked


def _steady_state_waits_for_nothing(session: Session, run: Run) -> bool:
    return optimizer_class(run.optimizer).steady_state and race_of(run) is None and not _search_trials_out(session, run)


def _search_trials_out(session: Session, run: Run) -> int:
    """The optimizer's own trials queued or on a robot (service-added ones not counted)."""
    return session.scalar(
        select(func.count())
        .select_from(Trial)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run.id, Trial.state.in_([TrialState.QUEUED, TrialState.LEASED]), Individual.purpose == IndividualPurpose.SEARCH)
    )


# What a misbehaving optimizer can raise; a database error is not among them and rolls the request back.
OPTIMIZER_FAILURES = (ArithmeticError, AssertionError, LookupError, RuntimeError, TypeError, ValueError)


def _decide(session: Session, run: Run, optimizer: Optimizer) -> bool:
    """After a tell: end the run, or ask for the next batch (True if one was asked)."""
    stop = optimizer.stop()
    # Only a run with a target needs its best now (with LWR, the estimates cost O(n^2) per tell).
    best = _target_value(session, run) if run.target_fitness is not None else None
    if stop is not None and stop.failed:
        finish_run(session, run, RunState.FAILED, stop.message)
    elif best is not None and run.direction.reaches(best, run.target_fitness):
        finish_run(session, run, RunState.COMPLETED, f"target fitness {run.target_fitness:g} reached ({best:g})")
    elif stop is not None:
        _end_search(session, run, stop.message)
    elif _next_batch_over_budget(session, run):
        if optimizer.steady_state and _search_trials_out(session, run):
            return False  # the budget has promised them: end once they are in, not by cancelling them
        budget, used = run.config["max_real_trials"], committed_trials(session, run)
        if noise_settings(run).races:  # "130 of 200 used" read as a contradiction beside a finale that went on to 200 (issue 28)
            why = f"search budget: {used} of its {search_budget(run)} real trials used (the {budget}-trial budget less the racing finale's share), the next batch would need more"
        else:
            why = f"real-trial budget: {used} of {budget} used, the next batch would need more"
        _end_search(session, run, why)
    else:
        return ask_and_enqueue(session, run, optimizer)
    return False


def _end_search(session: Session, run: Run, why: str) -> None:
    if noise_settings(run).races and race_of(run) is None:
        start_race(session, run, why)
    else:
        finish_run(session, run, RunState.COMPLETED, why)


def _next_batch_over_budget(session: Session, run: Run) -> bool:
    """Would the next batch overrun the search's budget?

    Sized as the optimizer's part of the last batch plus the re-measurements a
    batch may add (the first batch has none: nothing was measured yet), which
    bounds its real trials.
    """
    budget = search_budget(run)
    if budget is None:
        return False
    return committed_trials(session, run) + next_batch_bound(session, run) > budget


def _target_value(session: Session, run: Run) -> float | None:
    """What target_fitness is compared with: the best single trial its backend did not declare noisy (noise off), else the best estimate."""
    if noise_settings(run).report == "single-trial":
        return confirmed_target_value(session, run)
    ranked = reported_order(run_estimates(session, run), run.direction)
    return ranked[0].estimate if ranked else None


def _told_values(session: Session, run: Run, individuals: list[Individual]) -> list[float | None]:
    settings = noise_settings(run)
    if settings.select_on != "trial":
        estimates = run_estimates(session, run, settings=settings.selection_settings())
        return [told_fitness(i, estimates) for i in individuals]
    if settings.calibrates:  # each its own trial, with its robot's drift taken out
        calibrated = {trial_id: value for trial_id, _genome, value in trial_values(session, run)}
        own = dict(
            session.execute(
                select(Trial.individual_id, Trial.id).where(Trial.individual_id.in_([i.id for i in individuals]), Trial.state == TrialState.DONE)
            ).all()
        )
        raw = [told_fitness(i) for i in individuals]
        return [None if value is None else calibrated.get(own.get(i.id), value) for i, value in zip(individuals, raw)]
    return [told_fitness(i) for i in individuals]

