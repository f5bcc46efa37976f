"""Run lifecycle: create a run, ask the optimizer for batches, tell it the outcomes, end the run.

Connects any optimizer (``evolution/registry.py``) and any robot kind
(``robot_kinds``) to the store.  Every function takes an open write session;
the caller owns the transaction, so "the last result of a batch arrives",
"the optimizer is told and its state saved" and "the next batch is queued"
commit together or not at all.

The flow for one batch:

1. ``optimizer.ask(n)`` proposes candidates; each becomes an individual
   (``number`` = the optimizer's number, ``batch`` = the ask's first number).
2. The sampling plan decides who gets a real trial; trials are queued.
3. Results settle individuals (measured, reused, predicted, or given up).
4. When every individual of a batch is settled, the batch is told in one
   ``tell``, the optimizer's state is saved, and the run either ends (the
   optimizer's ``stop()``, or ``target_fitness`` by the run's direction) or
   asks for more.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime as dt
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import case, exists, func, insert, or_, select, update
from sqlalchemy.orm import Session

from robot_kinds import RobotKind, get_kind
from server import events, schemas
from evolution.direction import Direction
from evolution.fields import restore
from evolution.genomes import GenomeSpace
from evolution.noise import NOISE_PRESETS, GenomeEstimate, NoiseSettings, halving_schedule, reported_order
from evolution.optimizer import Candidate, Evaluation, Optimizer
from evolution.registry import optimizer_class
from evolution.sampling import GenerationPlan, SamplingSettings, acquisition_order, next_adaptive_batch, plan_generation
from server.service.errors import Conflict, InvalidInput, NotFound
from server.service.optimizer_store import JournaledOptimizer, load_optimizer, save_optimizer, tell_op
from server.service.estimates import noise_settings, real_measurements, reported_bests, run_estimates, trial_values
from server.store.models import Individual, Lease, Robot, Run, RunRobot, Trial, TrialEvent, utcnow
from server.store.states import FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, RobotClass, RunState, TrialState

log = logging.getLogger("evohil.runs")


def trial_seed(run_seed: int, generation: int, index: int, copy: int = 0) -> int:
    """Start-pose seed of one trial, reproducible from the run seed alone."""
    state = np.random.SeedSequence([run_seed, generation, index, copy]).generate_state(1)
    return int(state[0] & 0x7FFFFFFF)


@dataclass(frozen=True)
class RunKind:
    """A run's robot kind with the run's kind options: everything genome- and fitness-shaped."""

    kind: RobotKind
    options: dict[str, Any]

    @property
    def space(self) -> GenomeSpace:
        return self.kind.genome_space(self.options)

    def genome_value(self, key: str) -> Any:
        """The stored genome text as its canonical JSON form."""
        return self.space.from_key(key)

    def decode(self, key: str) -> list[dict]:
        return self.kind.decode(self.space.from_key(key), self.options)


def run_kind(run: Run) -> RunKind:
    return run_kind_of(run.robot_kind, run.config)


def run_kind_of(robot_kind: str, config: dict[str, Any]) -> RunKind:
    """The same from a run's stored columns (the lease path reads them with Core, without loading the run)."""
    return RunKind(get_kind(robot_kind), config.get("kind_options", {}))


# ---- creating a run ------------------------------------------------------------------------


def create_run(session: Session, config: Any, default_max_attempts: int) -> Run:
    """``config`` is a validated run config (server.schemas.RunConfig)."""
    kind = get_kind(config.robot_kind)
    options = config.kind_options
    direction = kind.direction(options)
    optimizer_type = optimizer_class(config.optimizer)
    try:
        optimizer = optimizer_type(getattr(config, optimizer_type.settings_field), kind.genome_space(options), direction, config.seed)
    except ValueError as exc:  # e.g. a GA asked to search real vectors, x0 outside the box
        raise InvalidInput(f"{config.optimizer} cannot run robot kind {kind.name}: {exc}") from exc
    filled = config.model_copy(
        update={
            "trial_seconds": config.trial_seconds or kind.trial_seconds_default,
            "max_trial_attempts": config.max_trial_attempts or default_max_attempts,
            "noise": config.noise if config.noise is not None else default_noise(kind, options, config.max_real_trials),
        }
    )
    if filled.noise.calibrates:  # a malformed reference genome is the operator's error (422), not the first robot's
        kind.validate_genome(filled.noise.reference_genome, options, field="noise.reference_genome")
    _check_pairing(kind, options, optimizer_type, filled)
    run = Run(
        name=filled.name,
        robot_kind=kind.name,
        optimizer=filled.optimizer,
        config=filled.model_dump(mode="json"),
        optimizer_state={},
        direction=direction,
        state=RunState.RUNNING,
        generation=0,
        seed=filled.seed,
        trial_seconds=filled.trial_seconds,
        target_fitness=filled.target_fitness,
    )
    session.add(run)
    session.flush()
    if filled.robots is not None:
        _restrict_robots(session, run, filled.robots)
    # Before the first batch, so the event log reads in the order things happened (a refused run rolls both back).
    record_event(session, run, "run-created", {"optimizer": run.optimizer, "direction": direction.value})
    _ask_and_enqueue(session, run, optimizer)
    budget = search_budget(run)
    if budget is not None and (first_batch := committed_trials(session, run)) > budget:
        raise InvalidInput(
            f"max_real_trials {run.config['max_real_trials']} leaves {budget} real trials for the search, "
            f"but its first batch alone needs {first_batch}"
        )
    save_optimizer(session, run, optimizer)
    return run


def _restrict_robots(session: Session, run: Run, restriction: Any) -> None:
    """Which robots may measure the run (schemas.RobotRestriction): checked here, then by the lease query."""
    run.robot_class = RobotClass(restriction.robot_class) if restriction.robot_class else None
    if restriction.names is None:
        return
    robots = {r.name: r for r in session.scalars(select(Robot).where(Robot.name.in_(restriction.names)))}
    for name in restriction.names:
        robot = robots.get(name)
        if robot is None:
            raise InvalidInput(f"robots.names: no robot named {name!r} is registered")
        if robot.kind != run.robot_kind:
            raise InvalidInput(f"robots.names: {name} is a {robot.kind} robot, and the run's kind is {run.robot_kind}")
        if run.robot_class is not None and robot.robot_class != run.robot_class:
            raise InvalidInput(f"robots.names: {name} is {robot.robot_class.value}, and the run accepts only {run.robot_class.value} robots")
        if robot.revoked_at is not None:
            raise InvalidInput(f"robots.names: {name} is revoked")
    run.robots_restricted = True
    session.add_all(RunRobot(run_id=run.id, robot_id=robots[name].id) for name in dict.fromkeys(restriction.names))


def _check_pairing(kind: RobotKind, options: dict[str, Any], optimizer_type: type[Optimizer], config: Any) -> None:
    """Refuse, up front, what a kind or an optimizer cannot do (422), rather than a run that fails or stalls later."""
    if kind.surrogate_distance(options) is None:
        if config.surrogate.enabled:
            raise InvalidInput(f"robot kind {kind.name} has no distance for the LWR surrogate: surrogate.enabled must be false")
        if config.noise.estimate == "lwr":
            raise InvalidInput(f"robot kind {kind.name} has no distance for the LWR model: noise.estimate 'lwr' is not available, use 'mean' or 'shrunk'")
    if optimizer_type.steady_state:
        # Both work on a generation asked at once; a steady-state optimizer asks one or two at a time.
        if config.surrogate.enabled:
            raise InvalidInput(f"optimizer {optimizer_type.name} breeds one or two at a time: the surrogate's per-generation sampling plan does not apply; surrogate.enabled must be false")
        if config.noise.remeasure_per_generation:
            raise InvalidInput(f"optimizer {optimizer_type.name} has no generations to re-measure after: noise.remeasure_per_generation must be 0")


def default_noise(kind: RobotKind, options: dict[str, Any], max_real_trials: int | None) -> NoiseSettings:
    """The kind's noise preset for a run that names none; without a budget there is no finale to race in, so the same without one."""
    settings = NOISE_PRESETS[kind.default_noise(options)]
    if settings.races and max_real_trials is None:
        return dataclasses.replace(settings, race_fraction=0.0)
    return settings


def get_run(session: Session, run_id: int, *, for_update: bool = False) -> Run:
    """The run; ``for_update`` locks its row first, as every path that can breed or end it does.

    On PostgreSQL the lock is ``FOR NO KEY UPDATE``: it excludes every other
    such lock, and lets a claim that only references the run (its event's
    foreign key takes ``KEY SHARE``) go on; a plain ``FOR UPDATE`` made that
    claim wait for the run while it held a queued trial that the lock's
    holder might cancel: a deadlock.  SQLite renders nothing (BEGIN IMMEDIATE).
    """
    run = session.get(Run, run_id, with_for_update={"key_share": True} if for_update else None)
    if run is None:
        raise NotFound(f"run {run_id} does not exist")
    return run


# ---- asking: candidates become individuals and trials ------------------------------------


def _robot_capacity(session: Session, run: Run) -> int:
    """How many more trials the robots could take now: its kind's robots, less what is already out.

    0 while every robot has work (a steady-state optimizer then breeds
    nothing: it waits for the next result, and breeds from it); at least 1
    when nothing is out, so a run with no robot registered yet still starts.
    """
    may_measure = [Robot.kind == run.robot_kind, Robot.revoked_at.is_(None)]  # as the lease query decides
    if run.robot_class is not None:
        may_measure.append(Robot.robot_class == run.robot_class)
    if run.robots_restricted:
        may_measure.append(Robot.id.in_(select(RunRobot.robot_id).where(RunRobot.run_id == run.id)))
    robots = session.scalar(select(func.count()).select_from(Robot).where(*may_measure)) or 0
    revoked = select(Robot.id).where(Robot.revoked_at.is_not(None))
    out = session.scalar(
        select(func.count())
        .select_from(Trial)
        .where(
            Trial.run_id == run.id,
            Trial.state.in_([TrialState.QUEUED, TrialState.LEASED]),
            # A revoked robot's calibration trial (its lease expired after the revoke) waits for no one.
            or_(Trial.pinned_robot_id.is_(None), Trial.pinned_robot_id.not_in(revoked)),
        )
    )
    return max(robots - out, 0 if out else 1)


def _ask_and_enqueue(session: Session, run: Run, optimizer: Optimizer) -> bool:
    """Ask for as much work as the robots can take; False if the optimizer had nothing to give."""
    wanted = _robot_capacity(session, run)
    budget = search_budget(run)
    if budget is not None:  # an optimizer that asks as many as robots are free must not overrun the budget either
        wanted = min(wanted, max(0, budget - committed_trials(session, run) - noise_settings(run).remeasure_per_generation))
    candidates = optimizer.ask(wanted)
    if not candidates:
        return False
    individuals = _store_candidates(session, run, candidates)
    run.generation = max(run.generation, max(c.generation for c in candidates))
    _enqueue_batch(session, run, individuals)
    _add_remeasurements(session, run, batch=individuals[0].batch)
    record_event(session, run, "batch-asked", {"generation": candidates[0].generation, "candidates": len(candidates), "first_number": candidates[0].number})
    return True


def _store_candidates(session: Session, run: Run, candidates: list[Candidate]) -> list[Individual]:
    space = run_kind(run).space
    wanted = {p for c in candidates for p in c.parents}
    parent_ids = dict(
        session.execute(select(Individual.number, Individual.id).where(Individual.run_id == run.id, Individual.number.in_(wanted))).all()
    ) if wanted else {}
    ask_batch = candidates[0].number
    rows = []
    for c in candidates:
        parents = [parent_ids[p] for p in c.parents]
        rows.append(
            dict(
                run_id=run.id,
                number=c.number,
                batch=ask_batch if c.batch is None else c.batch,
                generation=c.generation,
                index_in_generation=c.index,
                genome=space.key(space.validate(c.genome)),
                parent_a_id=parents[0] if parents else None,
                parent_b_id=parents[1] if len(parents) > 1 else None,
                operator=c.operator,
                status=IndividualStatus.PENDING,
            )
        )
    # One bulk insert, then one query for them back: the unit of work took 2 s
    # of the write lock for a 10,000-individual generation (and an ordered
    # INSERT ... RETURNING runs row by row on SQLite).
    session.connection().execute(insert(Individual.__table__), rows)  # Core: the ORM's bulk path costs twice as much a row
    numbers = [c.number for c in candidates]
    stored = session.scalars(
        select(Individual).where(Individual.run_id == run.id, Individual.number.between(min(numbers), max(numbers)))
    ).all()
    by_number = {i.number: i for i in stored}
    return [by_number[n] for n in numbers]


def _enqueue_batch(session: Session, run: Run, individuals: list[Individual]) -> None:
    settings = sampling_settings(run)
    if not settings.enabled:
        # The seed's plain GA: every individual gets its own real trial.
        _enqueue_first_trials(session, run, individuals)
        return
    rk = run_kind(run)
    plan = plan_generation(
        individuals[0].generation,
        [i.genome for i in individuals],
        real_measurements(session, run),
        settings,
        rk.kind.surrogate_distance(rk.options),
        rk.space,
        run.direction,
    )
    _apply_plan(session, run, individuals, plan)


def sampling_settings(run: Run) -> SamplingSettings:
    return restore(SamplingSettings, run.config.get("surrogate", {}))


# ---- noise-aware evolution: the budget, re-measurements and the racing finale ------------------


def search_budget(run: Run) -> int | None:
    """Real trials the search may use: the budget less the share kept for the racing finale."""
    budget = run.config.get("max_real_trials")
    if budget is None:
        return None
    settings = noise_settings(run)
    return budget - (round(settings.race_fraction * budget) if settings.races else 0)


def committed_trials(session: Session, run: Run) -> int:
    """Trials measured or on their way to be: what the budget has promised.  A failed trial measured nothing and frees its place.

    The operator's own re-measurements are on top of the budget (see order_remeasurements).
    """
    return session.scalar(
        select(func.count())
        .select_from(Trial)
        .join(Individual, Individual.id == Trial.individual_id)
        .where(
            Trial.run_id == run.id,
            Trial.state.in_([TrialState.QUEUED, TrialState.LEASED, TrialState.DONE]),
            Individual.purpose != IndividualPurpose.VERIFY,
        )
    )


def _add_extra_trials(
    session: Session, run: Run, keys: list[str], purpose: IndividualPurpose, batch: int | None, operator: str, pinned_robot_id: int | None = None
) -> list[Individual]:
    """Trials of known genomes that the run service adds (not the optimizer's): one individual and one trial each.

    Their numbers are negative, so they never meet the optimizer's; their
    index places them after the generation's own individuals, which also
    gives their trials start poses of their own (trial_seed).
    """
    lowest = session.scalar(select(func.min(Individual.number)).where(Individual.run_id == run.id)) or 0
    number = min(lowest, 0) - 1
    batch = number if batch is None else batch
    added = []
    for key in keys:
        individual = Individual(
            run_id=run.id,
            number=number,
            batch=batch,
            generation=run.generation,
            index_in_generation=EXTRA_INDEX_BASE - number,
            genome=key,
            operator=operator,
            status=IndividualStatus.PENDING,
            purpose=purpose,
        )
        session.add(individual)
        added.append(individual)
        number -= 1
    session.flush()
    for individual in added:
        enqueue_trial(session, run, individual, copy=0, pinned_robot_id=pinned_robot_id)
    return added


EXTRA_INDEX_BASE = 1_000_000  # index_in_generation of service-added individuals: 1,000,001 and up


def _add_remeasurements(session: Session, run: Run, batch: int) -> None:
    """Re-measure the genomes with the best estimates, in the batch just asked (it is told once they are in too)."""
    count = noise_settings(run).remeasure_per_generation
    if not count:
        return
    ranked = reported_order(run_estimates(session, run), run.direction)
    keys = [e.key for e in ranked[:count]]
    if keys:
        _add_extra_trials(session, run, keys, IndividualPurpose.REMEASURE, batch, "remeasure")
        record_event(session, run, "remeasure-asked", {"generation": run.generation, "genomes": len(keys)})


# ---- re-measurements the operator asks for -----------------------------------------------
#
# "Is the reported best really the best?" is a question an operator asks
# while a run goes on and, most of all, once it has ended.  The answer costs
# robot time, so a person asks for it, and sees its price: these trials are
# on top of the run's max_real_trials (a finished run has no budget left to
# take them from, and a running one should not end its search early for
# them), they are leased even after the run ended (nothing else is ever
# queued in a finished run: _finish cancels the rest of the queue), and
# they pool into the genome's estimate like any other real trial, so the
# reported best and its mean move with them.  A finished run's state does
# not change: a completed run stays completed, with its end reason.  In a
# running run they are real trials like any other (one can reach the
# target); a cancel gives up the queued ones.


def order_remeasurements(session: Session, run_id: int, trials: int, individual_id: int | None) -> tuple[Individual, list[Trial]]:
    """Queue ``trials`` re-measurements of the reported best's genome (or of one individual's), each with a start pose of its own."""
    run = get_run(session, run_id, for_update=True)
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
    race = _race(run)
    if race is not None and race["phase"] == "racing" and not run.state.is_finished():
        # Successive halving measures every survivor alike; more trials of one would tip its rounds.
        raise Conflict(f"run {run.id} is in its racing finale, which measures its survivors alike; ask once the race is decided")
    waiting = remeasurement_counts(session, run.id)
    if waiting.queued + trials > schemas.MAX_QUEUED_REMEASUREMENTS:
        raise Conflict(
            f"run {run.id} already has {waiting.queued} re-measurements queued; at most {schemas.MAX_QUEUED_REMEASUREMENTS} may wait at once "
            f"(withdraw them with DELETE /api/v1/runs/{run.id}/remeasure, or ask for fewer)"
        )
    added = _add_extra_trials(session, run, [source.genome] * trials, IndividualPurpose.VERIFY, None, "operator-remeasure")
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
    withdrawn = _give_up_queued_remeasurements(session, run, keep_awaiting_late_results=True)
    if withdrawn:
        record_event(session, run, "remeasure-withdrawn", {"trials": withdrawn})
        mark_due(session, run)  # a running run's batch of them is settled now
    return withdrawn


def _give_up_queued_remeasurements(session: Session, run: Run, keep_awaiting_late_results: bool = False) -> int:
    where = [Trial.run_id == run.id, Trial.state == TrialState.QUEUED, Individual.purpose == IndividualPurpose.VERIFY]
    if keep_awaiting_late_results:
        expired = exists().where(Lease.trial_id == Trial.id, Lease.attempt == Trial.attempt, Lease.state == LeaseState.EXPIRED)
        where.append(~expired)
    queued = session.scalars(select(Trial).join(Individual, Individual.id == Trial.individual_id).where(*where).with_for_update(of=Trial)).all()
    now = utcnow()
    for trial in queued:
        trial.state = trial.state.check_transition(TrialState.CANCELLED)
        trial.finished_at = now
        session.get(Individual, trial.individual_id).status = IndividualStatus.GIVEN_UP  # settled: nothing will measure it
    return len(queued)


def remeasurement_counts(session: Session, run_id: int) -> schemas.TrialCounts:
    """The operator's re-measurements of a run, by trial state (schemas.TrialCounts)."""
    rows = session.execute(
        select(Trial.state, func.count())
        .join(Individual, Individual.id == Trial.individual_id)
        .where(Trial.run_id == run_id, Individual.purpose == IndividualPurpose.VERIFY)
        .group_by(Trial.state)
    ).all()
    return schemas.TrialCounts(**{state.value: n for state, n in rows})


def calibrate_robot(session: Session, run: Run, robot: Robot, after: IndividualPurpose = IndividualPurpose.SEARCH) -> None:
    """After a robot's result: queue it a reference trial when its last one is calibrate_every trials ago (or it has none).

    The reference trial is pinned to the robot and leased before anything
    else it could take.  It costs a trial of the search's budget, so none is
    queued once that budget is spent, nor during the racing finale (whose
    rounds measure every survivor on the robots of the moment alike).
    """
    settings = noise_settings(run)
    if not settings.calibrates or run.state.is_finished() or _race(run) is not None:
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
    _add_extra_trials(session, run, [key], IndividualPurpose.REFERENCE, None, "reference", pinned_robot_id=robot.id)
    record_event(session, run, "reference-asked", {"robot_id": robot.id, "trials_since_last": since})


def _race(run: Run) -> dict[str, Any] | None:
    return (run.noise_state or {}).get("race")


def _start_race(session: Session, run: Run, why: str) -> None:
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
        _finish(session, run, RunState.COMPLETED, f"{why}; no racing finale: {len(ranked)} measured genome(s), {available} trial(s) left")
        return
    survivors = [e.key for e in ranked[: schedule[0].survivors]]
    _cancel_queued_trials(session, run, purpose=IndividualPurpose.SEARCH)  # a steady-state search may have offspring queued
    # Re-measurements asked before the finale would be leased during it, ahead of its rounds, and tip them.
    if given_up := _give_up_queued_remeasurements(session, run):
        record_event(session, run, "remeasure-given-up", {"trials": given_up, "why": "the racing finale measures its survivors alike"})
    run.noise_state = {
        **(run.noise_state or {}),
        "race": {
            "phase": "racing",
            "round": 0,
            "schedule": [[r.survivors, r.trials_each] for r in schedule],
            "survivors": survivors,
            "budget": available,
            "started_after": why,
        },
    }
    record_event(session, run, "race-started", {"why": why, "budget": available, "rounds": len(schedule), "candidates": len(survivors)})
    _enqueue_race_round(session, run)


def _enqueue_race_round(session: Session, run: Run) -> None:
    race = _race(run)
    survivors, each = race["schedule"][race["round"]]
    keys = [key for key in race["survivors"][:survivors] for _ in range(each)]
    _add_extra_trials(session, run, keys, IndividualPurpose.RACE, None, f"race-round-{race['round']}")


def _race_step(session: Session, run: Run) -> None:
    """A round of the finale is in: keep the better half by estimate, and measure them, or name the winner."""
    race = dict(_race(run))
    estimates = run_estimates(session, run)
    ranked = _rank_keys(race["survivors"], estimates, run.direction)
    race["round"] += 1
    if race["round"] < len(race["schedule"]):
        race["survivors"] = ranked[: race["schedule"][race["round"]][0]]
        run.noise_state = {**run.noise_state, "race": race}
        _enqueue_race_round(session, run)
        return
    winner = estimates[ranked[0]]
    race.update(
        phase="decided",
        round=len(race["schedule"]) - 1,
        survivors=ranked[:1],
        winner=winner.key,
        # Re-measurements measured after this trial overrule the verdict (estimates.reported_bests).
        last_trial_id=session.scalar(select(func.max(Trial.id)).where(Trial.run_id == run.id)),
    )
    run.noise_state = {**run.noise_state, "race": race}
    record_event(session, run, "race-decided", {"estimate": winner.estimate, "trials": winner.trials, "mean": winner.mean})
    _finish(
        session,
        run,
        RunState.COMPLETED,
        f"{race['started_after']}; racing finale decided: estimate {winner.estimate:.6g} (mean {winner.mean:.6g} over {winner.trials} real trials)",
    )


def _rank_keys(keys: list[str], estimates: dict[str, GenomeEstimate], direction: Direction) -> list[str]:
    # A survivor whose every race trial failed still has its earlier trials, so it is always in the estimates.
    return [e.key for e in reported_order({k: estimates[k] for k in keys if k in estimates}, direction)]


def _apply_plan(session: Session, run: Run, individuals: list[Individual], plan: GenerationPlan) -> None:
    for index, (mean, _error) in plan.predicted.items():
        individuals[index].predicted_fitness = mean
    _enqueue_first_trials(session, run, [individuals[index] for index in plan.real])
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


def _more_real_trials_wanted(session: Session, run: Run, individuals: list[Individual]) -> tuple[list[Individual], int]:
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


def _request_more_real_trials(session: Session, run: Run, individuals: list[Individual]) -> bool:
    """Adaptive k: queue the trials ``_more_real_trials_wanted`` chose; False if it chose none."""
    wanted, pairs = _more_real_trials_wanted(session, run, individuals)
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


def enqueue_trial(
    session: Session, run: Run, individual: Individual, copy: int, replaces: Trial | None = None, pinned_robot_id: int | None = None
) -> Trial:
    pinned = replaces.pinned_robot_id if replaces is not None else pinned_robot_id
    trial = Trial(**_trial_row(run, individual, copy, pinned_robot_id=pinned), replaces_trial_id=replaces.id if replaces else None)
    session.add(trial)
    session.flush()
    return trial


def _trial_row(run: Run, individual: Individual, copy: int, pinned_robot_id: int | None = None) -> dict[str, Any]:
    """A queued trial's columns: one trial (enqueue_trial) or a batch of first trials (_enqueue_first_trials)."""
    return dict(
        pinned_robot_id=pinned_robot_id,
        run_id=run.id,
        individual_id=individual.id,
        robot_kind=run.robot_kind,
        state=TrialState.QUEUED,
        attempt=0,
        max_attempts=run.config["max_trial_attempts"],
        trial_seed=trial_seed(run.seed, individual.generation, individual.index_in_generation, copy),
        trial_seconds=run.trial_seconds,
    )


def _enqueue_first_trials(session: Session, run: Run, individuals: list[Individual]) -> None:
    """Each individual's first trial, in order, as one bulk insert: one flush a trial held the write lock 6 s for 10,000."""
    if individuals:
        session.connection().execute(insert(Trial.__table__), [_trial_row(run, individual, copy=0) for individual in individuals])


def record_event(session: Session, run: Run, event: str, detail: dict | None = None, trial: Trial | None = None, lease_id: int | None = None) -> None:
    session.add(TrialEvent(run_id=run.id, trial_id=trial.id if trial else None, lease_id=lease_id, event=event, detail=detail))
    ids = {"run_id": run.id, "trial_id": trial.id if trial else None, "lease_id": lease_id}
    events.pending(session, event, **{k: v for k, v in ids.items() if v is not None}, **(detail or {}))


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


# ---- telling: settled batches go back to the optimizer -----------------------------------


def mark_due(session: Session, run: Run, now: dt.datetime | None = None) -> None:
    """The run has something for the conductor (server/service/conductor.py): settled results to tell, a batch to breed.

    Written in the caller's transaction; once it commits, the conductor is
    woken (``Database.write`` runs the commit hooks).  The earliest mark stands:
    ``due_at`` says how long the run has waited.
    """
    if run.due_at is None:
        run.due_at = now or utcnow()
    session.info.setdefault(DUE_RUN_IDS, set()).add(run.id)


DUE_RUN_IDS = "evohil_due_runs"  # Session.info key: the runs this transaction marked due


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
    if run.state.is_finished() or run.optimizer_state_id is None:
        return None
    told = []
    for batch in _settled_batches(session, run):
        search = _search_of(_batch_individuals(session, run, batch))
        if search and not _more_real_trials_wanted(session, run, search)[0]:
            told.append((batch, search))
    if not told:
        return None
    optimizer = load_optimizer(session, run, live_optimizers)
    if keep_original:
        live_optimizers.put((run.id, run.optimizer_state_id), optimizer)
        optimizer = copy.deepcopy(optimizer)
    batches = [(batch, _fingerprint(search)) for batch, search in told]
    tells = [[Evaluation(i.number, value) for i, value in zip(search, _told_values(session, run, search))] for _batch, search in told]
    started = time.perf_counter()
    try:
        for evaluations in tells:
            optimizer.tell(evaluations)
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
    if (
        plan is not None
        and plan.run_id == run.id
        and plan.state_id == run.optimizer_state_id
        and [(batch, _fingerprint(search)) for batch, search in told[:planned]] == plan.batches
    ):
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
    if run.state.is_finished():
        return False
    batches = _settled_batches(session, run)
    if not batches:
        return False
    optimizer, race_round_in = None, False
    try:
        with session.begin_nested():  # an optimizer failure undoes its half-done batch, nothing else
            told: list[tuple[int, list[Individual]]] = []
            for batch in batches:
                individuals = _batch_individuals(session, run, batch)
                search = _search_of(individuals)
                if search and _request_more_real_trials(session, run, search):
                    continue
                for individual in individuals:
                    individual.told = True  # the optimizer hears of its own; the others are the run service's
                if not search:
                    race_round_in = race_round_in or any(i.purpose == IndividualPurpose.RACE for i in individuals)
                    continue
                told.append((batch, search))
            if told:
                optimizer = _told_optimizer(session, run, told, plan, strict)
            if race_round_in and _race(run) and _race(run)["phase"] == "racing":
                _race_step(session, run)
            if optimizer is None and _steady_state_waits_for_nothing(session, run):
                # Only a service-added trial (a calibration reference) settled, while a
                # steady-state search has nothing out: it asked 0 while that trial held
                # the robot, so nothing else would ever ask it again.
                optimizer = JournaledOptimizer(load_optimizer(session, run))
            if optimizer is None:
                return False
            # A search result that comes in during the racing finale is told (the
            # optimizer's record stays whole) but asks for nothing: the search is over.
            asked = _decide(session, run, optimizer) if _race(run) is None else False
    except OPTIMIZER_FAILURES as exc:
        # The optimizer cannot go on (pycma diverged, a replay did not match):
        # the result that got here is kept, the run ends with the reason.
        log.exception("run %d: optimizer %s failed", run.id, run.optimizer)
        _finish(session, run, RunState.FAILED, f"optimizer {run.optimizer} failed: {type(exc).__name__}: {exc}")
        return False
    save_optimizer(session, run, optimizer)  # in the conductor's transaction, with the batch it told and the one it asked
    return asked


def _steady_state_waits_for_nothing(session: Session, run: Run) -> bool:
    return optimizer_class(run.optimizer).steady_state and _race(run) is None and not _search_trials_out(session, run)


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
        _finish(session, run, RunState.FAILED, stop.message)
    elif best is not None and run.direction.reaches(best, run.target_fitness):
        _finish(session, run, RunState.COMPLETED, f"target fitness {run.target_fitness:g} reached ({best:g})")
    elif stop is not None:
        _end_search(session, run, stop.message)
    elif _next_batch_over_budget(session, run):
        if optimizer.steady_state and _search_trials_out(session, run):
            return False  # the budget has promised them: end once they are in, not by cancelling them
        budget = run.config["max_real_trials"]
        _end_search(session, run, f"real-trial budget: {committed_trials(session, run)} of {budget} used, the next batch would need more")
    else:
        return _ask_and_enqueue(session, run, optimizer)
    return False


def _end_search(session: Session, run: Run, why: str) -> None:
    if noise_settings(run).races and _race(run) is None:
        _start_race(session, run, why)
    else:
        _finish(session, run, RunState.COMPLETED, why)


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


def next_batch_bound(session: Session, run: Run) -> int:
    """At most this many real trials in the next batch: the optimizer's last batch, and the re-measurements."""
    last_batch = session.scalar(select(func.max(Individual.batch)).where(Individual.run_id == run.id))
    asked = session.scalar(
        select(func.count())
        .select_from(Individual)
        .where(Individual.run_id == run.id, Individual.batch == last_batch, Individual.purpose == IndividualPurpose.SEARCH)
    )
    return asked + noise_settings(run).remeasure_per_generation


def _target_value(session: Session, run: Run) -> float | None:
    """What target_fitness is compared with: the best single trial (noise off), else the best estimate."""
    if noise_settings(run).report == "single-trial":
        return best_real_fitness(session, run)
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


def told_fitness(individual: Individual, estimates: dict[str, GenomeEstimate] | None = None) -> float | None:
    """What the optimizer is told: the settled fitness (measured, reused or predicted), or None when given up.

    With ``estimates`` (noise.select_on = estimate), a really measured genome
    is told its estimate at this moment instead of its own trial.
    """
    if individual.status == IndividualStatus.EVALUATED and individual.fitness is not None:
        if estimates and individual.fitness_source == FitnessSource.REAL and individual.genome in estimates:
            return estimates[individual.genome].estimate
        return individual.fitness
    return None


def best_real_fitness(session: Session, run: Run) -> float | None:
    """The best single real trial; reference trials only calibrate and never count."""
    best = func.max if run.direction is Direction.MAXIMIZE else func.min
    return session.scalar(
        select(best(Individual.fitness)).where(
            Individual.run_id == run.id, Individual.fitness_source == FitnessSource.REAL, Individual.purpose != IndividualPurpose.REFERENCE
        )
    )


def _finish(session: Session, run: Run, state: RunState, reason: str) -> None:
    run.state = run.state.check_transition(state)
    run.end_reason = reason
    run.finished_at = utcnow()
    if state == RunState.CANCELLED:  # the operator stops everything of the run's that waits, what they asked included
        if given_up := _give_up_queued_remeasurements(session, run):
            record_event(session, run, "remeasure-given-up", {"trials": given_up, "why": "the run was cancelled"})
        _cancel_queued_trials(session, run)
    else:  # a run that ends by its own rules keeps the re-measurements its operator asked for: they are why it is watched
        _cancel_queued_trials(session, run, but_purpose=IndividualPurpose.VERIFY)
    record_event(session, run, f"run-{state.value}", {"reason": reason})


def drop_trials_pinned_to(session: Session, robot_id: int) -> None:
    """A revoked robot's queued calibration trials: they measure that robot, so nobody else may run them.

    They are cancelled and their runs move on; a steady-state run counted
    them as out, and bred nothing while they waited (found by a review).
    """
    runs = session.scalars(select(Trial.run_id).where(Trial.pinned_robot_id == robot_id, Trial.state == TrialState.QUEUED).distinct()).all()
    session.execute(
        update(Trial).where(Trial.pinned_robot_id == robot_id, Trial.state == TrialState.QUEUED).values(state=TrialState.CANCELLED, finished_at=utcnow())
    )
    for run_id in runs:
        run = get_run(session, run_id, for_update=True)
        if run.state == RunState.RUNNING:
            mark_due(session, run)


def _cancel_queued_trials(session: Session, run: Run, purpose: IndividualPurpose | None = None, but_purpose: IndividualPurpose | None = None) -> None:
    where = [Trial.run_id == run.id, Trial.state == TrialState.QUEUED]
    if purpose is not None:
        where.append(Trial.individual_id.in_(select(Individual.id).where(Individual.run_id == run.id, Individual.purpose == purpose)))
    if but_purpose is not None:
        where.append(Trial.individual_id.not_in(select(Individual.id).where(Individual.run_id == run.id, Individual.purpose == but_purpose)))
    session.execute(update(Trial).where(*where).values(state=TrialState.CANCELLED, finished_at=utcnow()))


def pause_run(session: Session, run_id: int) -> Run:
    return _change_state(session, run_id, RunState.PAUSED)


def resume_run(session: Session, run_id: int) -> Run:
    return _change_state(session, run_id, RunState.RUNNING)


def cancel_run(session: Session, run_id: int) -> Run:
    """Queued trials are cancelled; trials on a robot right now are told to abort at their next heartbeat (the operator's re-measurements are not)."""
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
