"""Runs: create one (checking the kind, the optimizer and the config belong together), pause, resume and cancel it.

Connects any optimizer (``evolution/registry.py``) and any robot kind
(``robot_kinds``) to the store.  The other policies of the run service are
their own modules (see ``run_rows``).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from robot_kinds import RobotKind, get_kind
from evolution.noise import NOISE_PRESETS, NoiseSettings
from evolution.optimizer import Candidate, Optimizer
from evolution.registry import optimizer_class
from server.service.errors import Conflict, InvalidInput
from server.service.optimizer_store import JournaledOptimizer, save_optimizer
from server.store.models import Robot, Run, RunRobot, Trial, utcnow
from server.store.states import RobotClass, RunState, TrialState

from server.service import batches
from server.service.run_rows import committed_trials, finish_run, get_run, mark_due, record_event, search_budget

log = logging.getLogger("evohil.runs")


@dataclasses.dataclass
class RunDraft:
    """A run checked and built, not stored yet: ``draft_run``, then ``ask_first_batch`` (reading only), then ``store_run`` (writing)."""

    run: Run
    optimizer: JournaledOptimizer
    robot_names: list[str] | None  # the run's restriction to named robots, if any
    first_batch: list[Candidate] = dataclasses.field(default_factory=list)


def draft_run(config: Any, default_max_attempts: int) -> RunDraft:
    """``config`` is a validated run config (server.schemas.RunConfig); what needs no database is checked here (422)."""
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
    restriction = filled.robots
    run = Run(
        name=filled.name,
        robot_kind=kind.name,
        optimizer=filled.optimizer,
        config=filled.model_dump(mode="json"),
        optimizer_state=optimizer.state_dict(),  # the fresh optimizer's: a rebuild replays the first ask from it
        optimizer_seq=0,
        optimizer_snapshot_seq=0,
        direction=direction,
        state=RunState.RUNNING,
        generation=0,
        seed=filled.seed,
        trial_seconds=filled.trial_seconds,
        target_fitness=filled.target_fitness,
        robot_class=RobotClass(restriction.robot_class) if restriction is not None and restriction.robot_class else None,
        robots_restricted=False,
    )
    return RunDraft(run, JournaledOptimizer(optimizer), restriction.names if restriction is not None else None)


def ask_first_batch(session: Session, draft: RunDraft) -> None:
    """The optimizer's first ask, before the write transaction (breeding 10,000 took 0.1 s of SQLite's write lock)."""
    draft.first_batch = batches.ask_first_batch(session, draft.run, draft.optimizer, draft.robot_names)


def create_run(session: Session, config: Any, default_max_attempts: int) -> Run:
    """All in the caller's write transaction (tools, benchmarks, tests); the API asks before its write transaction instead."""
    draft = draft_run(config, default_max_attempts)
    ask_first_batch(session, draft)
    return store_run(session, draft)


def store_run(session: Session, draft: RunDraft) -> Run:
    """Store the drafted run and queue its first batch; the rest of a big batch is the conductor's (batches.store_next_chunk)."""
    run = draft.run
    session.add(run)
    session.flush()
    if draft.robot_names is not None:
        _restrict_robots(session, run, draft.robot_names)
    # Before the first batch, so the event log reads in the order things happened (a refused run rolls both back).
    record_event(session, run, "run-created", {"optimizer": run.optimizer, "direction": run.direction.value})
    batches.enqueue_asked(session, run, draft.first_batch)
    save_optimizer(session, run, draft.optimizer)
    budget = search_budget(run)
    if budget is not None and (first_batch := committed_trials(session, run) + batches.unstored_candidates(session, run)) > budget:
        raise InvalidInput(
            f"max_real_trials {run.config['max_real_trials']} leaves {budget} real trials for the search, "
            f"but its first batch alone needs {first_batch}"
        )
    return run


def _restrict_robots(session: Session, run: Run, names: list[str]) -> None:
    """Only these robots may measure the run (schemas.RobotRestriction): checked here, then by the lease query."""
    robots = {r.name: r for r in session.scalars(select(Robot).where(Robot.name.in_(names)))}
    for name in names:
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
    session.add_all(RunRobot(run_id=run.id, robot_id=robots[name].id) for name in dict.fromkeys(names))


def _check_pairing(kind: RobotKind, options: dict[str, Any], optimizer_type: type[Optimizer], config: Any) -> None:
    """Refuse, up front, what a kind or an optimizer cannot do (422), rather than a run that fails or stalls later."""
    if kind.surrogate_distance(options) is None:
        if config.surrogate.enabled:
            raise InvalidInput(f"robot kind {kind.name} has no distance for the LWR surrogate: surrogate.enabled must be false")
        if config.noise.estimate in ("lwr", "outcome"):
            raise InvalidInput(f"robot kind {kind.name} has no distance for the LWR model: noise.estimate {config.noise.estimate!r} is not available, use 'mean' or 'shrunk'")
    if config.noise.estimate == "outcome" and kind.failed_trial_at_most(options) is None:
        raise InvalidInput(f"robot kind {kind.name} declares no failed-trial threshold: noise.estimate 'outcome' is not available, use 'mean', 'shrunk' or 'lwr'")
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


def pause_run(session: Session, run_id: int) -> Run:
    return _change_state(session, run_id, RunState.PAUSED)


def resume_run(session: Session, run_id: int) -> Run:
    return _change_state(session, run_id, RunState.RUNNING)


def cancel_run(session: Session, run_id: int) -> Run:
    """Queued trials are cancelled; trials on a robot right now are told to abort at their next heartbeat (the operator's re-measurements are not)."""
    run = get_run(session, run_id, for_update=True)
    if not run.state.can_become(RunState.CANCELLED):
        raise Conflict(f"run {run_id} is {run.state.value} and cannot be cancelled")
    finish_run(session, run, RunState.CANCELLED, "cancelled by operator")
    return run


def archive_run(session: Session, run_id: int, archived: bool, now: dt.datetime) -> Run:
    """Take an ended run off the default run list (archived=False puts it back); nothing of it is deleted.  Idempotent."""
    run = get_run(session, run_id, for_update=True)
    if archived and run.state in (RunState.RUNNING, RunState.PAUSED):
        raise Conflict(f"run {run_id} is {run.state.value}: only an ended run is archived (cancel it first, or let it finish)")
    if archived != (run.archived_at is not None):
        run.archived_at = now if archived else None
        record_event(session, run, "run-archived" if archived else "run-unarchived")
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

