"""A run's rows and the few rules every policy of the run service shares.

The run service is split by policy (issue 25): creation and lifecycle
(``runs``), batches (``batches``: ask, store, queue), the sampling plan and
its twins (``sampling_plan``), re-measurements (``remeasurements``), drift
calibration (``calibration``), the racing finale (``racing``), and telling
(``telling``: what the conductor does with a due run).  This module is what
they all stand on: the run's kind, reading a run, the budget, the event
log, queuing a trial, the "due" mark, and ending a run.  Every function
takes an open session; the caller owns the transaction.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import exists, func, insert, select, update
from sqlalchemy.orm import Session

from robot_kinds import RobotKind, get_kind
from robot_kinds.base import PoseMark, mark_of_trial
from server import events
from evolution.direction import Direction
from evolution.fields import restore
from evolution.genomes import GenomeSpace
from evolution.noise import GenomeEstimate
from evolution.sampling import SamplingSettings
from server.service.errors import NotFound
from server.service.estimates import noise_settings
from server.store.models import Individual, Lease, Run, Trial, TrialEvent, utcnow
from server.store.states import RaceState, FitnessSource, IndividualPurpose, IndividualStatus, LeaseState, RunState, TrialState



def trial_seed(run_seed: int, generation: int, index: int, copy: int = 0) -> int:
    """Start-pose seed of one trial, reproducible from the run seed alone."""
    state = np.random.SeedSequence([run_seed, generation, index, copy]).generate_state(1)
    return int(state[0] & 0x7FFFFFFF)


@dataclass(frozen=True)
class RunKind:
    """A run's robot kind with the run's kind options: everything genome- and fitness-shaped."""

    kind: RobotKind
    options: dict[str, Any]
    pose_card_marks: int | None = None  # start_pose.pose_card's marks, None for a run without a card

    @property
    def space(self) -> GenomeSpace:
        return self.kind.genome_space(self.options)

    def genome_value(self, key: str) -> Any:
        """The stored genome text as its canonical JSON form."""
        return self.space.from_key(key)

    def decode(self, key: str) -> list[dict]:
        return self.kind.decode(self.space.from_key(key), self.options)

    def pose_card(self) -> tuple[PoseMark, ...] | None:
        """The marks of the run's pose card, or None for a run without one."""
        return None if self.pose_card_marks is None else self.kind.pose_card(self.options, self.pose_card_marks)

    def start_mark(self, seed: int) -> PoseMark | None:
        """The mark a trial with this seed starts on, for a run with a pose card."""
        card = self.pose_card()
        return None if card is None else card[mark_of_trial(seed, len(card)) - 1]


def run_kind(run: Run) -> RunKind:
    return run_kind_of(run.robot_kind, run.config)


def run_kind_of(robot_kind: str, config: dict[str, Any]) -> RunKind:
    """The same from a run's stored columns (the lease path reads them with Core, without loading the run)."""
    card = (config.get("start_pose") or {}).get("pose_card")
    return RunKind(get_kind(robot_kind), config.get("kind_options", {}), None if not card else int(card["marks"]))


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


def sampling_settings(run: Run) -> SamplingSettings:
    return restore(SamplingSettings, run.config.get("surrogate", {}))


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


def add_extra_trials(
    session: Session, run: Run, keys: list[str], purpose: IndividualPurpose, batch: int | None, operator: str, pinned_robot_id: int | None = None,
    trial_seeds: list[int] | None = None,
) -> list[Individual]:
    """Trials of known genomes that the run service adds (not the optimizer's): one individual and one trial each.

    Their numbers are negative, so they never meet the optimizer's; their
    index places them after the generation's own individuals, which also
    gives their trials start poses of their own (trial_seed), unless
    ``trial_seeds`` (one per key) says which.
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
    for n, individual in enumerate(added):
        enqueue_trial(session, run, individual, copy=0, pinned_robot_id=pinned_robot_id, seed=None if trial_seeds is None else trial_seeds[n])
    return added


# index_in_generation of service-added individuals: 1,000,001 and up.  Nothing reads it to tell them
# apart (their purpose says what they are); it stays because their trials' start poses are seeded
# from it (trial_seed), and a new rule would change every re-measurement's pose from the benchmarks'.
EXTRA_INDEX_BASE = 1_000_000
# The index of a generation's shared start pose (noise.search_poses 'generation'): below the service-added ones, above any population.
SHARED_POSE_INDEX = 999_999


def give_up_queued_remeasurements(session: Session, run: Run, keep_awaiting_late_results: bool = False) -> int:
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


def race_of(run: Run) -> RaceState | None:
    """The run's racing finale, None before it (or without one)."""
    return RaceState.of(run.noise_state)


def save_race(run: Run, race: RaceState) -> None:
    run.noise_state = {**(run.noise_state or {}), "race": race.stored()}


def enqueue_trial(
    session: Session, run: Run, individual: Individual, copy: int, replaces: Trial | None = None, pinned_robot_id: int | None = None,
    seed: int | None = None,
) -> Trial:
    pinned = replaces.pinned_robot_id if replaces is not None else pinned_robot_id
    row = _trial_row(run, individual, copy, pinned_robot_id=pinned)
    if seed is not None:
        row["trial_seed"] = seed
    trial = Trial(**row, replaces_trial_id=replaces.id if replaces else None)
    session.add(trial)
    session.flush()
    return trial


def _trial_row(run: Run, individual: Individual, copy: int, pinned_robot_id: int | None = None, generation_pose: bool | None = None) -> dict[str, Any]:
    """A queued trial's columns: one trial (enqueue_trial) or a batch of first trials (enqueue_first_trials).

    ``generation_pose``: noise.search_poses is 'generation' (None: read it from the run's settings).
    """
    if generation_pose is None:
        generation_pose = noise_settings(run).search_poses == "generation"
    shared = generation_pose and individual.purpose == IndividualPurpose.SEARCH
    return dict(
        pinned_robot_id=pinned_robot_id,
        run_id=run.id,
        individual_id=individual.id,
        robot_kind=run.robot_kind,
        state=TrialState.QUEUED,
        attempt=0,
        max_attempts=run.config["max_trial_attempts"],
        # A generation's search trials on one pose (search_poses 'generation'): the optimizer compares them paired.
        trial_seed=trial_seed(run.seed, individual.generation, SHARED_POSE_INDEX if shared else individual.index_in_generation, copy),
        trial_seconds=run.trial_seconds,
    )


def enqueue_first_trials(session: Session, run: Run, individuals: list[Individual]) -> None:
    """Each individual's first trial, in order, as one bulk insert: one flush a trial held the write lock 6 s for 10,000."""
    if individuals:
        generation_pose = noise_settings(run).search_poses == "generation"
        session.connection().execute(insert(Trial.__table__), [_trial_row(run, individual, copy=0, generation_pose=generation_pose) for individual in individuals])


def record_event(session: Session, run: Run, event: str, detail: dict | None = None, trial: Trial | None = None, lease_id: int | None = None) -> None:
    session.add(TrialEvent(run_id=run.id, trial_id=trial.id if trial else None, lease_id=lease_id, event=event, detail=detail))
    ids = {"run_id": run.id, "trial_id": trial.id if trial else None, "lease_id": lease_id}
    events.pending(session, event, **{k: v for k, v in ids.items() if v is not None}, **(detail or {}))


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


def next_batch_bound(session: Session, run: Run) -> int:
    """At most this many real trials in the next batch: the optimizer's last batch, and the re-measurements."""
    last_batch = session.scalar(select(func.max(Individual.batch)).where(Individual.run_id == run.id))
    asked = session.scalar(
        select(func.count())
        .select_from(Individual)
        .where(Individual.run_id == run.id, Individual.batch == last_batch, Individual.purpose == IndividualPurpose.SEARCH)
    )
    return asked + noise_settings(run).remeasure_per_generation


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


def finish_run(session: Session, run: Run, state: RunState, reason: str) -> None:
    run.state = run.state.check_transition(state)
    run.end_reason = reason
    run.finished_at = utcnow()
    if state == RunState.CANCELLED:  # the operator stops everything of the run's that waits, what they asked included
        if given_up := give_up_queued_remeasurements(session, run):
            record_event(session, run, "remeasure-given-up", {"trials": given_up, "why": "the run was cancelled"})
        cancel_queued_trials(session, run)
    else:  # a run that ends by its own rules keeps the re-measurements its operator asked for: they are why it is watched
        cancel_queued_trials(session, run, but_purpose=IndividualPurpose.VERIFY)
    record_event(session, run, f"run-{state.value}", {"reason": reason})


def cancel_queued_trials(session: Session, run: Run, purpose: IndividualPurpose | None = None, but_purpose: IndividualPurpose | None = None) -> None:
    where = [Trial.run_id == run.id, Trial.state == TrialState.QUEUED]
    if purpose is not None:
        where.append(Trial.individual_id.in_(select(Individual.id).where(Individual.run_id == run.id, Individual.purpose == purpose)))
    if but_purpose is not None:
        where.append(Trial.individual_id.not_in(select(Individual.id).where(Individual.run_id == run.id, Individual.purpose == but_purpose)))
    session.execute(update(Trial).where(*where).values(state=TrialState.CANCELLED, finished_at=utcnow()))

